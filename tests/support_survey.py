"""Surveys the emulated plant produces from its known field (plant_models/data/
radiation_field.toml, or a field given): a lockstep session that drives a path of body twists
while a McapRecorder logs it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

T0_NS = 1_700_000_000_000_000_000


def record_survey(path: Path, legs: list[tuple[tuple[float, float, float], float]], *, seed: int = 0,
                  field: Any = None) -> Path:
    """Boot, enable, then each leg ``((vx, vy, wz), seconds)`` in turn; the log at ``path``."""
    from ammr.bridge.recorder import McapRecorder
    from ammr.hil_tests.rig import LockstepRig

    rig = LockstepRig(seed=seed, plant_kwargs={"field": field} if field is not None else None)
    rec = McapRecorder(path, rig.spec, t0_unix_ns=T0_NS)
    rec.attach(rig.core)
    rig.on_frame_seen(lambda seen: rec.tap(seen.sender, seen.frame))
    rig.start()
    for twist, dur in legs:
        end = rig.t_s + dur
        while rig.t_s < end - 1e-9:
            rig.command(rig.core.set_twist, *twist)
            rig.run_for(min(0.05, end - rig.t_s))
    rec.finish()
    assert rec.error is None, rec.error
    return path


def lawnmower(x_len_m: float, rows: int, spacing_m: float, speed_m_s: float = 0.4):
    """Rows along x (alternating), strafing ``spacing_m`` left between them."""
    legs = []
    for i in range(rows):
        legs.append(((speed_m_s if i % 2 == 0 else -speed_m_s, 0.0, 0.0), x_len_m / speed_m_s))
        if i < rows - 1:
            legs.append(((0.0, 0.25, 0.0), spacing_m / 0.25))
    return legs
