"""A short recorded lockstep session for the recorder and `ammr log` tests: the rig boots,
enables, moves the arm and drives an arc while a McapRecorder logs everything."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

T0_NS = 1_700_000_000_123_456_789   # a fixed t0: the stamps are predictable


@dataclass
class Session:
    path: Path
    t0_ns: int
    frames: list = field(default_factory=list)      # SeenFrame, everything on the bus
    odometry: list = field(default_factory=list)    # OdometryState, as the bridge emitted them
    joints: list = field(default_factory=list)
    imu: list = field(default_factory=list)
    dose: list = field(default_factory=list)
    events: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)      # the recorder's own counts
    state: Any = None                               # the bridge's final BridgeState
    t_end_s: float = 0.0


def record_session(path: Path, *, drive_s: float = 1.5, seed: int = 0, **recorder_kwargs: Any) -> Session:
    from ammr.bridge.recorder import McapRecorder
    from ammr.hil_tests.rig import LockstepRig

    rig = LockstepRig(seed=seed)
    s = Session(Path(path), T0_NS)
    core = rig.core
    for topic, sink in (("odometry", s.odometry), ("joints", s.joints), ("imu", s.imu), ("dose", s.dose),
                        ("event", s.events)):
        core.subscribe(topic, sink.append)
    rec = McapRecorder(path, rig.spec, t0_unix_ns=T0_NS, **recorder_kwargs)
    rec.attach(core)
    rig.on_frame_seen(lambda seen: rec.tap(seen.sender, seen.frame))
    rig.start()
    rig.command(core.set_joint_targets, (0.1, -1.2, 1.2, -1.57, -1.57, 0.2))
    end = rig.t_s + drive_s
    while rig.t_s < end - 1e-9:
        rig.command(core.set_twist, 0.4, 0.1, 0.5)
        rig.run_for(0.05)
    rec.finish()
    assert rec.error is None, rec.error
    s.frames = list(rig.frames)
    s.counts = dict(rec.counts)
    s.state = core.state()
    s.t_end_s = rig.t_s
    return s


def cut_demo_short(monkeypatch: Any, steps: int = 10) -> None:
    """`ammr demo`'s program replaced by ``steps`` x 50 ms of driving an arc (the CLI, the rig and
    the recorder as the demo wires them; the square and the arm circle left out)."""
    from ammr.tools import demo_cmd

    def short_program(rig: Any, mode: str, progress: Any) -> Any:
        rig.start()
        for _ in range(steps):
            rig.command(rig.bridge.set_twist, 0.3, 0.0, 0.2)
            rig.run_for(0.05)
        return demo_cmd.DemoResult(mode=mode, arm_samples=1)

    monkeypatch.setattr(demo_cmd, "_program", short_program)
