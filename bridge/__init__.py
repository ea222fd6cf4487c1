"""The robot-side runtime: BridgeCore (pure) and its drivers (CAN bus, MAVLink link, MCAP recorder)."""
