"""``ammr mutants``: the mutation score of the lockstep HIL suites over the catalogue of
deliberate defects in :mod:`ammr.hil_tests.mutants` (one pytest process per mutant)."""

from __future__ import annotations

import argparse
import os
import random
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor


def add_subparser(sub) -> None:
    p = sub.add_parser("mutants", help="apply each catalogued defect and run the lockstep HIL suites against it",
                       description="Run the lockstep HIL suites once per deliberate defect (hil_tests/mutants.py) "
                                   "and report which are killed (a test fails) and which survive.")
    p.add_argument("--sample", type=int, metavar="N", help="a random sample of N mutants (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sample (default 0)")
    p.add_argument("--only", metavar="NAME,...", help="these mutants only")
    p.add_argument("--list", action="store_true", help="list the catalogue and exit")
    p.add_argument("--timeout", type=float, default=60.0, help="per-test deadline in the runs (s, default 60)")
    p.add_argument("--pytest-args", default="", help="extra pytest arguments (e.g. '-k safety')")
    p.add_argument("--jobs", type=int, default=1, help="mutants run in parallel (default 1)")
    p.add_argument("--no-baseline", action="store_true",
                   help="skip the run without a mutant (by default it runs first and must pass)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ammr.errors import InputError
    from ammr.hil_tests.mutants import MUTANTS, by_name

    if args.list:
        for m in MUTANTS:
            print(f"{m.name:34s} {m.category:9s} {m.description}")
        return 0
    chosen = [by_name(n.strip()) for n in args.only.split(",") if n.strip()] if args.only else list(MUTANTS)
    if args.sample is not None:
        if args.sample < 1:
            raise InputError(f"--sample {args.sample}: must be >= 1", field="sample", value=args.sample)
        chosen = random.Random(args.seed).sample(chosen, min(args.sample, len(chosen)))
    # The real-time ground-station suite is left out: under load a wall-clock flake would count as a kill.
    base_cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "--pyargs", "ammr.hil_tests",
                "--ignore-glob=*test_ground_station.py", "--hil-timeout", str(args.timeout), *shlex.split(args.pytest_args)]

    def run_one(name: str | None) -> tuple[int, float, str, str]:
        env = dict(os.environ, AMMR_HIL_TARGET="lockstep")
        env.pop("AMMR_MUTANT", None)
        if name:
            env["AMMR_MUTANT"] = name
        t0 = time.perf_counter()
        r = subprocess.run(base_cmd, env=env, capture_output=True, text=True)
        first = next((ln for ln in r.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))), "")
        return r.returncode, time.perf_counter() - t0, first, r.stdout[-3000:] + r.stderr[-3000:]

    if not args.no_baseline:
        rc, dt, first, tail = run_one(None)
        print(f"{'(no mutant)':34s} {'':9s} {'pass' if rc == 0 else 'FAIL':9s} {dt:6.1f} s  {first[:110]}", flush=True)
        if rc != 0:
            print(tail, file=sys.stderr)
            raise InputError("the HIL suites fail without a mutant: fix that first (a kill would mean nothing)",
                             field="baseline", value=rc)
    killed, survived, broken = [], [], []
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for m, (rc, dt, first, tail) in zip(chosen, pool.map(lambda m: run_one(m.name), chosen)):
            if rc == 0:
                survived.append(m)
                verdict = "SURVIVED"
            elif rc == 1:
                killed.append(m)
                verdict = "killed"
            else:
                broken.append(m)
                verdict = f"error {rc}"
                print(tail, file=sys.stderr)
            print(f"{m.name:34s} {m.category:9s} {verdict:9s} {dt:6.1f} s  {first[:110]}", flush=True)
    n = len(killed) + len(survived)
    print(f"mutation score: {len(killed)}/{n} killed" + (f" ({100 * len(killed) / n:.0f} %)" if n else "")
          + (f"; survived: {', '.join(m.name for m in survived)}" if survived else "")
          + (f"; errors: {', '.join(m.name for m in broken)}" if broken else ""))
    return 0 if not survived and not broken else 1
