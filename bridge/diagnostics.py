"""What ``/diagnostics`` says about the bridge and each board: one definition, used by the MCAP
recorder and the ROS node alike (diagnostic_msgs/DiagnosticStatus fields as plain tuples)."""

from __future__ import annotations

import dataclasses
import math

from ammr.bridge.state import BridgeState, NodeHealth, SafetyFlag

__all__ = ["OK", "WARN", "ERROR", "STALE", "Status", "fmt_number", "node_status", "bridge_status"]

#: diagnostic_msgs/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3
_OK, _DWARN, _DERROR, _STALE = OK, WARN, ERROR, STALE

#: ``(level, name, message, hardware_id, [(key, value)])``
Status = tuple[int, str, str, str, list[tuple[str, str]]]


def fmt_number(x: float) -> str:
    """A number as diagnostics show it: 6 significant digits, "inf" for infinity."""
    return "inf" if x == math.inf else f"{x:.6g}"


def node_status(h: NodeHealth) -> tuple[int, str, str, str, list[tuple[str, str]]]:
    state = h.state.name.lower() if h.state is not None else "unknown"
    if h.heartbeats == 0:
        level, msg = _STALE, "no heartbeat yet"
    elif not h.alive:
        level, msg = _DERROR, f"heartbeat lost ({fmt_number(h.heartbeat_age_s)} s)"
    elif h.state is not None and h.state.name == "FAULT":
        level, msg = _DERROR, "fault" + (f": {', '.join(h.fault_names)}" if h.fault_names else "")
    elif h.faults:
        level, msg = _DWARN, "faults: " + (", ".join(h.fault_names) or f"0x{h.faults:04X}")
    elif h.state is not None and h.state.name != "OPERATIONAL":
        level, msg = _DWARN, state
    else:
        level, msg = _OK, state
    values = [("state", state), ("alive", str(h.alive).lower()), ("heartbeat_age_s", fmt_number(h.heartbeat_age_s)),
              ("uptime_s", fmt_number(h.uptime_s)), ("heartbeats", str(h.heartbeats)), ("lost_count", str(h.lost_count)),
              ("faults", f"0x{h.faults:04X}"), ("fault_names", ",".join(h.fault_names)),
              ("mode", "" if h.mode is None else str(h.mode)),
              ("e2e_repeated", str(h.e2e_repeated)), ("e2e_wrong_sequence", str(h.e2e_wrong_sequence)),
              ("e2e_crc_errors", str(h.e2e_crc_errors)),
              ("board_e2e_crc_errors", str(h.board_e2e_crc_errors)),
              ("board_e2e_seq_errors", str(h.board_e2e_seq_errors)),
              ("can_tx_errors", str(h.can_tx_errors)), ("can_rx_errors", str(h.can_rx_errors))]
    return level, f"ammr/{h.name}", msg, f"{h.name} (node {h.node_id})", values


_BRIDGE_WARN = (SafetyFlag.WHEEL_NODE_LOST | SafetyFlag.ARM_NODE_LOST | SafetyFlag.SENSOR_NODE_LOST
                | SafetyFlag.ARM_STREAM_STOPPED | SafetyFlag.GCS_LOST | SafetyFlag.ARM_FEEDBACK_OUT_OF_RANGE)


def bridge_status(st: BridgeState) -> tuple[int, str, str, str, list[tuple[str, str]]]:
    flags = st.flags
    names = [f.name.lower() for f in SafetyFlag if f and f in flags and f.name]
    if flags & SafetyFlag.ESTOP:
        level = _DERROR
    elif flags & _BRIDGE_WARN:
        level = _DWARN
    else:
        level = _OK
    shown = [n for n in names if n != "disabled"]
    msg = ("enabled" if st.enabled else "disabled") + (f"; {', '.join(shown)}" if shown else "")
    rx = st.rx
    values = [("enabled", str(st.enabled).lower()), ("flags", ",".join(names)), ("flags_raw", str(int(flags))),
              ("tx_frames", str(st.tx_frames))]
    values += [(f"rx_{f.name}", str(getattr(rx, f.name))) for f in dataclasses.fields(rx)]
    if st.bus_voltage_v is not None:
        values.append(("bus_voltage_v", fmt_number(st.bus_voltage_v)))
    if st.base is not None:
        values.append(("twist_commanded", ",".join(fmt_number(v) for v in st.base.twist_commanded)))
    if st.arm is not None:
        values.append(("arm_stream", st.arm.mode + (f" ({st.arm.reason})" if st.arm.reason else "")))
    return level, "ammr/bridge", msg, "host", values
