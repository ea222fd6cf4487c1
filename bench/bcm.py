"""Periodic transmission on SocketCAN: the kernel's broadcast manager against the user-space loop.

Needs a kernel with AF_CAN and vcan0; where the machine has none, run it in the project's
kernel (and say so next to the figures -- a user-mode kernel's timers are not a machine's)::

    ammr kernel run -- python bench/bcm.py

Each phase sends WheelCommand (10 ms, alive counter + CRC) for ``--seconds`` while the same
load runs: ``--busy`` Python threads decoding CAN frames in the sender's process and ``--hogs``
CPU-bound processes beside it. A listener socket records the kernel's receive timestamps; the
figure is the p99 (and max) of the period error |dt - T| between consecutive frames.

- ``loop``: the bridge's user-space path -- a RealtimeRunner endpoint polled every 10 ms, the
  frame sent from the loop thread (0.2 ms switch interval, as the bridge runs);
- ``kernel``: the same runner with WheelCommand handed to the broadcast manager
  (``kernel_cyclic``: a 16-frame ring, renewed by the loop -- the bridge on SocketCAN);
- baseline ``send_periodic``: python-can's socketcan ``send_periodic`` (also the BCM, no E2E
  counter, no dead man's handle);
- baseline ``reference``: a separate process that sleeps to 10 ms deadlines (no GIL, no work):
  its own lateness, the floor the scheduler sets at that moment.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(__file__))

from _util import machine, print_table  # noqa: E402


def _stats(samples: list[float]) -> tuple[float, float, int]:
    s = sorted(samples)
    if not s:
        return math.nan, math.nan, 0
    return s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)], s[-1], len(s)


def _hog(stop) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _reference(seconds: float, q) -> None:
    period = 0.010
    late = []
    t_next = time.monotonic() + period
    t_end = time.monotonic() + seconds
    while t_next < t_end:
        d = t_next - time.monotonic()
        if d > 0:
            time.sleep(d)
        late.append(time.monotonic() - t_next)
        t_next += period
    q.put(late)


class _WheelSender:
    """An endpoint that sends WheelCommand every period (what the bridge core does)."""

    def __init__(self, spec) -> None:
        from ammr.protocol.codec import Codec
        from ammr.protocol.messages import WheelCommand

        self.name, self.channels = "host", ("can0",)
        self.codec = Codec(spec)
        self.msg = WheelCommand(1.0, -1.0, 1.0, -1.0)
        self.period = spec.frame("WheelCommand").period_s
        self.due = 0.0

    def on_frame(self, frame) -> None:
        pass

    def next_wakeup_s(self) -> float:
        return self.due

    def poll(self, t_s: float):
        from ammr.protocol.frame import Frame

        if t_s < self.due:
            return []
        self.due = max(self.due + self.period, t_s)   # a late poll is not caught up in a burst
        fid, data = self.codec.encode(self.msg)
        return [Frame(fid, data, t_s, "can0")]


def _busy(stop, spec) -> None:
    from ammr.protocol.codec import Codec
    from ammr.protocol.messages import WheelSpeeds

    codec = Codec(spec)
    fid, data = codec.encode(WheelSpeeds(1.0, 1.0, 1.0, 1.0))
    while not stop.is_set():
        for _ in range(200):
            codec.decode(fid, data)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--busy", type=int, default=1, help="CPU-bound Python threads in the sender's process")
    ap.add_argument("--hogs", type=int, default=1, help="CPU-bound processes beside it")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--rt-priority", type=int, default=None, metavar="N",
                    help="also run the loop and kernel phases with the runner's loop thread in SCHED_FIFO N "
                         "(as `ammr bridge --rt-priority N`)")
    args = ap.parse_args()

    import can

    from ammr.bridge.runtime import kernel_cyclic_frames
    from ammr.firmware_spec import default_spec
    from ammr.runtime.canbus import BusConfig, bus_factory, open_bus
    from ammr.runtime.realtime import RealtimeRunner
    from ammr.tools.kernel import GUEST_MARKER, host_has_socketcan

    why = host_has_socketcan("vcan0")
    if why is not None:
        print(f"bench/bcm.py needs AF_CAN and vcan0 ({why}); run it as: ammr kernel run -- python bench/bcm.py",
              file=sys.stderr)
        return 2
    spec = default_spec()
    wid = spec.frame("WheelCommand").frame_id
    period = spec.frame("WheelCommand").period_s
    vcan = BusConfig("socketcan", "vcan0")
    results: dict[str, list[float]] = {}

    def measure(name: str, start, stop_fn) -> None:
        listener = open_bus(vcan)
        stamps: list[float] = []
        done = threading.Event()

        def listen() -> None:
            while not done.is_set():
                m = listener.recv(0.05)
                if m is not None and m.arbitration_id == wid:
                    stamps.append(m.timestamp)

        th = threading.Thread(target=listen, daemon=True)
        th.start()
        stop = threading.Event()
        busy = [threading.Thread(target=_busy, args=(stop, spec), daemon=True) for _ in range(args.busy)]
        pstop = mp.Event()
        hogs = [mp.Process(target=_hog, args=(pstop,), daemon=True) for _ in range(args.hogs)]
        for b in busy + hogs:
            b.start()
        ref_q = mp.Queue()
        ref = mp.Process(target=_reference, args=(args.seconds, ref_q), daemon=True)
        ref.start()        # forked before the sender opens its sockets (a child must not share them)
        handle = start()
        time.sleep(args.seconds)
        stop_fn(handle)
        stop.set()
        pstop.set()
        ref_late = ref_q.get(timeout=10)
        ref.join(5)
        for b in busy + hogs:
            b.join(5)
        done.set()
        th.join(2)
        listener.shutdown()
        errs = [abs((b - a) - period) for a, b in zip(stamps[5:], stamps[6:])]
        results.setdefault(name, []).extend(errs)
        results.setdefault(f"reference (during {name})", []).extend(ref_late)

    def fifo(prio: int) -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))   # the calling (loop) thread only

    def run_loop(kernel: bool, rt_priority: int | None = None):
        def start():
            ep = _WheelSender(spec)
            cyc = kernel_cyclic_frames(spec, ("WheelCommand",), sets=()) if kernel else None
            r = RealtimeRunner([ep], {"can0": bus_factory(vcan)}, switch_interval_s=0.0002,
                               kernel_cyclic=cyc, name="bench")
            r.start()
            if rt_priority is not None:
                r.call(lambda: fifo(rt_priority))     # the same call Bridge(rt_priority=N) makes
            return r
        return start

    restarts: dict[str, list[int]] = {}    # phase -> [restarts, renewals]

    def stop_kernel(name: str):
        def stop(r) -> None:
            k = r._ports["can0"].kcyc
            if k is not None:
                acc = restarts.setdefault(name, [0, 0])
                for _, (_, renewals, rs) in k.stats().items():
                    acc[0] += rs
                    acc[1] += renewals
            r.stop()
        return stop

    def start_periodic():
        from ammr.protocol.codec import Codec
        from ammr.protocol.messages import WheelCommand

        bus = open_bus(vcan)
        fid, data = Codec(spec).encode(WheelCommand(1.0, -1.0, 1.0, -1.0))
        task = bus.send_periodic(can.Message(arbitration_id=fid, data=data, is_extended_id=False), period)
        return bus, task

    def stop_periodic(h) -> None:
        bus, task = h
        task.stop()
        bus.shutdown()

    in_guest = os.environ.get(GUEST_MARKER) == "1"
    print(f"bench/bcm.py: {machine()}; kernel {os.uname().release}"
          + (" (the project's user-mode Linux: its timers are not a real machine's)" if in_guest else ""))
    print(f"load: {args.busy} busy thread(s) in the sender, {args.hogs} CPU hog process(es); "
          f"{args.rounds} round(s) x {args.seconds:g} s per phase\n")
    for _ in range(args.rounds):
        measure("loop (user space, the bridge without BCM)", run_loop(False), lambda r: r.stop())
        measure("kernel (BCM ring + dead man's handle)", run_loop(True), stop_kernel("kernel"))
        if args.rt_priority is not None:
            measure(f"loop, loop thread SCHED_FIFO {args.rt_priority}", run_loop(False, args.rt_priority),
                    lambda r: r.stop())
            measure(f"kernel, loop thread SCHED_FIFO {args.rt_priority}", run_loop(True, args.rt_priority),
                    stop_kernel(f"kernel, SCHED_FIFO {args.rt_priority}"))
        measure("baseline: python-can send_periodic (BCM)", start_periodic, stop_periodic)
    rows = [("sender", "p99 |dt-T| ms", "max ms", "frames")]
    for name, errs in results.items():
        p99, mx, n = _stats(errs)
        rows.append((name, f"{p99 * 1e3:.3f}", f"{mx * 1e3:.3f}", str(n)))
    print_table(rows)
    for name, (rs, renewals) in restarts.items():
        print(f"\n{name} phases: {renewals} renewals, {rs} restarts (a restart: the loop was later "
              "than the dead man's count, the cycle had stopped)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
