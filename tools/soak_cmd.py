"""``ammr soak``: the random-fault soak in lockstep (the engine is :mod:`ammr.hil_tests.soak`)."""

from __future__ import annotations

import argparse
import json
import time


def add_subparser(sub) -> None:
    p = sub.add_parser("soak", help="random commands and random faults in lockstep, invariants checked",
                       description="Run the bridge against the emulated plant in lockstep under random plausible "
                                   "commands and random faults; report the figures and every invariant violation "
                                   "with the seed, the time and a command that replays it.")
    p.add_argument("--hours", type=float, default=1.0, help="simulated hours (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of commands and faults (default 0)")
    p.add_argument("--faults", metavar="KIND,...", help="fault kinds to draw from (default: all of them)")
    p.add_argument("--fault-every", type=float, default=3.0, metavar="S",
                   help="mean simulated seconds between fault starts (default 3)")
    p.add_argument("--stop-at", type=float, metavar="T_S", help="stop at this simulated time (replaying a violation)")
    p.add_argument("--stop-on-violation", action="store_true", help="stop at the first violation")
    p.add_argument("--ignore", metavar="CLASS,...", default="",
                   help="invariant classes whose violations do not fail the exit status (still reported)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ammr.errors import InputError
    from ammr.hil_tests.soak import INVARIANTS, SoakOptions, run_soak
    from ammr.plant_models.faults import KINDS

    kinds = tuple(k.strip() for k in args.faults.split(",") if k.strip()) if args.faults else KINDS
    ignore = tuple(k.strip() for k in args.ignore.split(",") if k.strip())
    bad = [k for k in ignore if k not in INVARIANTS]
    if bad:
        raise InputError(f"--ignore {','.join(bad)}: not an invariant class ({', '.join(INVARIANTS)})",
                         field="ignore", value=args.ignore)
    if not args.hours > 0:
        raise InputError(f"--hours {args.hours}: must be > 0", field="hours", value=args.hours)
    opts = SoakOptions(duration_s=args.hours * 3600.0, seed=args.seed, kinds=kinds, fault_every_s=args.fault_every,
                       stop_at_s=args.stop_at, stop_on_violation=args.stop_on_violation)
    t0 = time.perf_counter()
    report = run_soak(opts)
    wall = time.perf_counter() - t0
    report.figures["wall_s"] = round(wall, 1)
    report.figures["real_time_factor"] = round(report.simulated_s / wall, 2) if wall > 0 else 0.0
    if args.json:
        print(json.dumps({"seed": opts.seed, "simulated_s": report.simulated_s, "counts": report.counts,
                          "checks": report.checks, "faults": report.faults, "commands": report.commands,
                          "figures": report.figures,
                          "violations": [{"kind": v.kind, "t_s": v.t_s, "detail": v.detail, "replay": v.replay}
                                         for v in report.violations]}, indent=2))
    else:
        print("\n".join(report.lines()))
    return 0 if report.ok(ignore) else 1
