"""The arm's joint set on SocketCAN: sent by the kernel's broadcast manager (the default) against
the bridge's loop, the plant as a separate process on vcan0, a moving arm.

Needs a kernel with AF_CAN and vcan0; where the machine has none, run it in the project's kernel
(and say so next to the figures -- a user-mode kernel's timers are not a machine's)::

    ammr kernel run --rt 20 -- python bench/arm_set.py

Each phase boots the plant (``ammr plant`` on vcan0, its own process), builds the HIL rig's
Bridge on vcan0 -- ``kernel``: ``Bridge(kernel_arm_set=True)``, the default; ``unlocked``: the
same without the phase lock (``KernelCyclicSetTask(phase_lock=False)``: the kernel's timer on
its own clock); ``loop``: ``kernel_arm_set=False`` -- settles the arm and streams a Cartesian circle (one pose per ArmSync
period, as a motion planner would) for ``--seconds``. From the rig's sniffer (kernel receive
stamps) and the plant's arm board:

- the ArmSync period error |dt - T| (p50, p99, max): how evenly the sets reach the board;
- sets per second the board received, against the loop's 125 (the kernel's timer is a second
  clock: only ever late, so it sends fewer);
- the sets the board rejected, and how many of them the task spoiled itself (an update that may
  have landed late: rejected whole, never applied torn);
- the updates the task put a set later than it first planned (its write took longer than the
  lead: a braking set went out first);
- the baselines in the same run: the unlocked and loop phases, and the loop's own wake lateness
  (p99) in each.

The phases alternate for ``--rounds`` rounds, so a busy spell of the machine hits all alike.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from _util import machine, print_table  # noqa: E402


def _phase(name: str, seconds: float) -> dict[str, float]:
    import functools

    import numpy as np

    from ammr.hil_tests.plugin import make_rig
    from ammr.hil_tests.test_ik_stream import Q_HOME, circle, settle_at, stream
    from ammr.runtime import bcm

    init = bcm.KernelCyclicSetTask.__init__
    if name == "unlocked":   # (the baseline: the same task with its timer on its own clock)
        bcm.KernelCyclicSetTask.__init__ = functools.partialmethod(init, phase_lock=False)  # type: ignore[method-assign]
    rig = make_rig("socketcan:vcan0", "process", kernel_arm_set=name != "loop")
    try:
        rig.start()
        settle_at(rig, Q_HOME)
        T0 = rig.bridge.arm_kin.fk(Q_HOME)
        t0 = rig.t_s
        stream(rig, lambda t: circle(T0, 0.10, 2.0, t), seconds)
        t1 = rig.t_s
        rig.run_for(0.2)
        period = rig.spec.frame("ArmSync").period_s
        stamps = np.array([t for t, _ in rig.messages_of("ArmSync", since_s=t0) if t <= t1])
        err = np.abs(np.diff(stamps) - period)
        _, status = rig.expect("ArmStatus", timeout_s=0.5)
        buses = rig.runner.stats.buses.values()
        bumps = sum(b.kernel_late_sets for b in buses)
        updates = sum(b.kernel_set_updates for b in buses)
        return {
            "later": bumps / updates if updates else float("nan"),
            "p50": float(np.percentile(err, 50)), "p99": float(np.percentile(err, 99)), "max": float(err.max()),
            "rate": (len(stamps) - 1) / float(stamps[-1] - stamps[0]),
            "rejected": float(status.sync_rejects), "spoiled": float(rig.kernel_spoiled_sets()),
            "late_p99": float(rig.runner.stats.wake_late_p99_s),
        }
    finally:
        rig.close()
        bcm.KernelCyclicSetTask.__init__ = init  # type: ignore[method-assign]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="streaming time per phase")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()

    from ammr.tools.kernel import GUEST_MARKER, host_has_socketcan

    why = host_has_socketcan("vcan0")
    if why is not None:
        print(f"bench/arm_set.py needs AF_CAN and vcan0 ({why}); run it as: "
              "ammr kernel run --rt 20 -- python bench/arm_set.py", file=sys.stderr)
        return 2
    phases = ("kernel", "unlocked", "loop")
    results: dict[str, list[dict[str, float]]] = {name: [] for name in phases}
    for r in range(args.rounds):
        for name in phases:
            res = _phase(name, args.seconds)
            results[name].append(res)
            print(f"round {r + 1} {name}: p99 {res['p99'] * 1e3:.2f} ms, {res['rate']:.1f} sets/s, "
                  f"{res['rejected']:.0f} rejected", file=sys.stderr, flush=True)
    where = "the project's user-mode kernel" if os.environ.get(GUEST_MARKER) else "this machine's kernel"
    print(f"# {machine()}; {where}; {args.rounds} rounds x {args.seconds:.0f} s of a moving arm per phase")
    rows = [["phase", "ArmSync |dt-T| p50", "p99", "max", "sets/s (loop: 125)", "rejected (spoiled)",
             "updates a set later", "loop wake late p99"]]
    for name in phases:
        for res in results[name]:
            rows.append([name, f"{res['p50'] * 1e3:.2f} ms", f"{res['p99'] * 1e3:.2f} ms", f"{res['max'] * 1e3:.2f} ms",
                         f"{res['rate']:.1f}", f"{res['rejected']:.0f} ({res['spoiled']:.0f})",
                         "-" if res["later"] != res["later"] else f"{res['later'] * 100:.1f} %",
                         f"{res['late_p99'] * 1e3:.2f} ms"])
    print_table(rows)
    k = sorted(x["p99"] for x in results["kernel"])
    lo = sorted(x["p99"] for x in results["loop"])
    print(f"p99 ratio kernel / loop (medians of the rounds): {k[len(k) // 2] / lo[len(lo) // 2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
