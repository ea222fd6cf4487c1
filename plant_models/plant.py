"""The emulated robot: the world's physics and one firmware model per board, assembled from the spec.

``RobotPlant(spec)`` gives the boards as endpoints (``plant.nodes``) and the physics as
``plant.advance(t_s)``; a runner drives both. The plant is pure: seeded, no clock, no I/O once
built (the constructor reads the shipped radiation field when given no field, as ``default_spec()``
reads the shipped spec; :func:`load_field` is that loader, here and not in the physics core).
"""

from __future__ import annotations

from pathlib import Path

from ammr.firmware_spec.spec import Spec
from ammr.plant_models.firmware.arm import ArmBoard
from ammr.plant_models.firmware.base import FirmwareNode
from ammr.plant_models.firmware.sensor import SensorBoard
from ammr.plant_models.firmware.wheel import WheelBoard
from ammr.plant_models.physics.drive import DriveModel
from ammr.plant_models.physics.radiation import DEFAULT_FIELD, RadiationField, parse_field
from ammr.plant_models.physics.world import World
from ammr.resources import read_toml

__all__ = ["RobotPlant", "load_field"]


def load_field(path: str | Path | None = None) -> RadiationField:
    """The radiation field in ``path`` (TOML, :mod:`ammr.plant_models.physics.radiation`'s schema),
    or the shipped default (``plant_models/data/radiation_field.toml``)."""
    data, source = read_toml(path, "ammr.plant_models", "data", DEFAULT_FIELD, what="radiation field")
    return parse_field(data, source)


class RobotPlant:
    def __init__(self, spec: Spec | None = None, *, seed: int = 0, drive: DriveModel | None = None,
                 dt_max_s: float = 0.001, t0_s: float = 0.0, field: RadiationField | str | Path | None = None) -> None:
        if spec is None:
            from ammr.firmware_spec import default_spec

            spec = default_spec()
        self.spec = spec
        modulus = 1 << spec.frame("WheelEncoders").payload_signals[0].length
        self.world = World(spec.robot, counter_modulus=modulus, seed=seed, drive=drive, dt_max_s=dt_max_s, t0_s=t0_s)
        self.wheel = WheelBoard(spec, self.world, t0_s=t0_s)
        self.arm = ArmBoard(spec, self.world, t0_s=t0_s)
        if not isinstance(field, RadiationField):
            field = load_field(field)   # a path, or None for the shipped field: read here, not in the board
        self.sensor = SensorBoard(spec, self.world, field=field, t0_s=t0_s)
        self.nodes: list[FirmwareNode] = [self.wheel, self.arm, self.sensor]

    # -- fault hooks (the explicit interface plant_models.faults drives) -----------------------
    @property
    def joint_count(self) -> int:
        return self.arm.n

    def set_encoder_stuck(self, wheel: int, stuck: bool) -> None:
        """Wheel slot ``wheel``'s (0-based, robot.toml wheel_order) encoder stops counting (or counts again)."""
        self.world.wheels.stuck[wheel] = bool(stuck)

    def set_joint_stalled(self, joint: int, stalled: bool) -> None:
        """Arm joint ``joint`` (0-based) does not move (or moves again)."""
        self.arm.joints.stalled[joint] = bool(stalled)

    def advance(self, t_s: float) -> None:
        self.world.advance(t_s)

    def node(self, name: str) -> FirmwareNode:
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(name)

    def events(self):
        """Every node's events, in time order."""
        return sorted((e for n in self.nodes for e in n.events), key=lambda e: e.t_s)
