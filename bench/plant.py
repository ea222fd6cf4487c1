"""Lockstep real-time factor of the emulated robot (issue: >= 100x on one core).

Runs the whole robot at nominal rates — wheel, arm and sensor boards, the physics on its 1 kHz
grid, the simulated bus with exact stuffing — against a host that commands the wheels and the
arm at the spec's rates, and reports simulated seconds per second. Baselines measured in the same
run, to show where the time goes: the physics alone (the world advanced on its grid, no frames),
and the frames alone (the same number of frames encoded, arbitrated, stuffed and decoded without
the boards' logic). Every figure is the best of ``--repeats`` runs; ``--clock cpu`` uses the
process's CPU time (the machine is shared).

    python bench/plant.py [--seconds 5] [--repeats 3] [--clock cpu] [--grid-ms 1]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _util import best_of, machine, print_table, use_cpu_time  # noqa: E402

from ammr.firmware_spec import default_spec  # noqa: E402
from ammr.runtime.bus import SimBus  # noqa: E402
from ammr.plant_models.plant import RobotPlant  # noqa: E402
from ammr.runtime.lockstep import LockstepRunner  # noqa: E402
from ammr.plant_models.scripted_host import ScriptedHost  # noqa: E402
from ammr.protocol.codec import Codec  # noqa: E402


def robot(spec, grid_s: float, with_bridge: bool):
    plant = RobotPlant(spec, dt_max_s=grid_s)
    if with_bridge:
        from ammr.bridge.core import BridgeCore

        host = BridgeCore(spec)
    else:
        host = ScriptedHost(spec, wheels=lambda t: (5.0 + math.sin(t), 5.0, 5.0, 5.0 - math.sin(t)),
                            joints=lambda t: tuple(0.3 * math.sin(0.5 * t + j) for j in range(6)))
    runner = LockstepRunner(spec, [host, *plant.nodes], advance=plant.advance)
    runner.run_until(0.6)
    if with_bridge:
        host.enable(t_s=runner.t_s)
        runner.run_until(1.0)
        host.set_joint_targets([0.3, -1.0, 1.0, -1.2, -1.5, 0.2], t_s=runner.t_s)
    else:
        host.enable()
        runner.run_until(1.0)
    return plant, host, runner


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="cpu")
    ap.add_argument("--grid-ms", type=float, default=1.0, help="physics grid (ms), robot.toml default 1")
    args = ap.parse_args()
    use_cpu_time(args.clock == "cpu")
    spec = default_spec()
    T, grid = args.seconds, args.grid_ms / 1000.0

    def measure(setup):
        """Best time of ``work()`` over fresh ``work, info = setup()`` pairs (setup not timed)."""
        best, info = math.inf, None
        for _ in range(args.repeats):
            work, info = setup()
            best = min(best, best_of(work, repeats=1))
        return best, info()

    def whole_robot(with_bridge):
        def setup():
            plant, host, runner = robot(spec, grid, with_bridge)
            t0, n0 = runner.t_s, runner.buses["can0"].stats.frames
            return (lambda: runner.run_until(t0 + T)), (lambda: runner.buses["can0"].stats.frames - n0)
        return setup

    # 1. the whole robot with a scripted host (the plant's own cost) and with the bridge core.
    results, frames = {}, {}
    for label, with_bridge in (("plant + scripted host", False), ("plant + bridge core (HIL)", True)):
        results[label], frames[label] = measure(whole_robot(with_bridge))

    # 2. baseline: the physics alone on the same grid for the same simulated time.
    def physics_setup():
        plant = RobotPlant(spec, dt_max_s=grid)
        plant.world.wheels.target_rad_s = [5.0, 5.0, 5.0, 5.0]
        plant.world.wheels.slew_rad_s2 = 60.0
        steps = round(T / grid)

        def work():
            for k in range(steps):
                plant.advance((k + 1) * grid)
        return work, (lambda: None)
    best_phys, _ = measure(physics_setup)

    # 3. baseline: as many frames through encode -> bus (arbitration, stuffing) -> decode.
    n = frames["plant + scripted host"]
    plant, host, runner = robot(spec, grid, False)
    recorded = []
    runner.taps.append(lambda s, f: recorded.append(f))
    runner.run_until(runner.t_s + 1.0)
    rx = Codec(spec)
    msgs = [rx.decode(f.arbitration_id, f.data) for f in recorded]
    reps = max(1, n // len(msgs))
    Frame = type(recorded[0])

    def frames_setup():
        tx, dec = Codec(spec), Codec(spec).decode
        bus = SimBus("can0")
        bus.attach("a")
        bus.attach("b")

        def work():
            t = 0.0
            for _ in range(reps):
                for m in msgs:
                    arb, data = tx.encode(m)
                    bus.submit("a", (Frame(arb, data, t, "can0"),), t)
                    bus.start(t)
                    t = bus.next_event_s()
                    for _, fr in bus.deliver_due(t):
                        dec(fr.arbitration_id, fr.data, fr.timestamp_s)
        return work, (lambda: None)
    best_frames, _ = measure(frames_setup)

    rows = [("what", f"{args.clock} s per {T:g} s simulated", "real-time factor", "frames/s of bus time")]
    for label, dt in results.items():
        rows.append((label, f"{dt:.3f}", f"{T / dt:.1f}x", f"{frames[label] / T:.0f}"))
    rows.append((f"baseline: physics alone ({args.grid_ms:g} ms grid)", f"{best_phys:.3f}", f"{T / best_phys:.1f}x", "-"))
    rows.append((f"baseline: {reps * len(msgs)} frames encode+bus+decode only", f"{best_frames:.3f}",
                 f"{T / best_frames:.1f}x", f"{reps * len(msgs) / T:.0f}"))
    print(f"bench/plant.py — lockstep real-time factor ({machine()})")
    print_table(rows)
    whole = results["plant + scripted host"]
    print(f"\nshare of the whole robot's time: physics {best_phys / whole:.0%}, frames through the codec and bus "
          f"{best_frames / whole:.0%}, the boards' logic and the runner the rest ({1 - (best_phys + best_frames) / whole:.0%})")
    print(f"target >= 100x: {'met' if T / whole >= 100 else 'NOT met'} ({T / whole:.1f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
