"""Lockstep real-time factor of the robot with a fault injector that has finished N faults.

Issue 13 measured 6.2 -> 2.8 -> 1.6 -> 0.5 (real-time factor) with 0 / 250 / 1,000 / 3,000
finished faults: the injector looked at every fault it had seen on every step. Here the same
robot (plant + scripted host at nominal rates, as ``bench/plant.py``) runs ``--seconds`` after
N short faults have come and gone; the baseline is the same robot with no fault, in the same
run, so the ratio is what to read (1.0: a finished fault costs nothing).

    python bench/faults.py [--seconds 2] [--repeats 3] [--clock cpu]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _util import best_of, machine, print_table, use_cpu_time  # noqa: E402

from ammr.firmware_spec import default_spec  # noqa: E402
from ammr.plant_models.faults import Fault, FaultInjector  # noqa: E402
from ammr.plant_models.plant import RobotPlant  # noqa: E402
from ammr.plant_models.scripted_host import ScriptedHost  # noqa: E402
from ammr.runtime.lockstep import LockstepRunner  # noqa: E402

KINDS = (lambda t: Fault("drop", "WheelCommand", at_s=t, duration_s=0.0005),
         lambda t: Fault("corrupt", "Heartbeat_Host", at_s=t, frames=1),
         lambda t: Fault("duplicate", "JointCommand", at_s=t, duration_s=0.0005),
         lambda t: Fault("silence", "sensor", at_s=t, duration_s=0.0005))


def robot(spec, n_faults: int, warmup_s: float):
    plant = RobotPlant(spec)
    host = ScriptedHost(spec, wheels=lambda t: (5.0 + math.sin(t), 5.0, 5.0, 5.0 - math.sin(t)),
                        joints=lambda t: tuple(0.3 * math.sin(0.5 * t + j) for j in range(6)))
    runner = LockstepRunner(spec, [host, *plant.nodes], advance=plant.advance)
    faults = [KINDS[i % len(KINDS)](0.7 + (warmup_s - 0.8) * i / max(n_faults, 1)) for i in range(n_faults)]
    inj = FaultInjector(plant, faults).attach(runner)
    runner.run_until(0.6)
    host.enable()
    runner.run_until(warmup_s)
    assert not inj.active(), "every fault is over before the measurement"
    return runner


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds measured")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="cpu")
    args = ap.parse_args()
    use_cpu_time(args.clock == "cpu")
    spec = default_spec()
    counts = (0, 250, 1000, 3000)
    best = {n: math.inf for n in counts}
    for _ in range(args.repeats):  # rounds interleave the sizes: a busy spell hits them alike
        for n in counts:
            runner = robot(spec, n, warmup_s=2.0)
            t0 = runner.t_s
            best[n] = min(best[n], best_of(lambda: runner.run_until(t0 + args.seconds), repeats=1))
    print(f"# {machine()}; {args.seconds:g} simulated s per run, best of {args.repeats}, {args.clock} clock")
    rows = [("finished faults", "real-time factor", "vs none")]
    for n in counts:
        rows.append((str(n), f"{args.seconds / best[n]:.1f}", f"{best[0] / best[n]:.2f}"))
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
