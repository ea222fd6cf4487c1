"""The sensor board (placeholder until the sensor emulation lands): heartbeat and node state only."""

from __future__ import annotations

from ammr.firmware_spec.spec import Spec
from ammr.plant_models.firmware.base import FirmwareNode
from ammr.plant_models.physics.world import World

__all__ = ["SensorBoard"]


class SensorBoard(FirmwareNode):
    def __init__(self, spec: Spec, world: World, *, t0_s: float = 0.0) -> None:
        self.world = world
        super().__init__(spec, "sensor", t0_s=t0_s)
