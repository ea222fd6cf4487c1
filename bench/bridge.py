"""Bridge benchmarks: the core's hot path, command latency, periodic transmission under load.

    python bench/bridge.py [--seconds 4] [--rounds 3] [--busy 1] [--repeats 7] [--skip a,b,c]

(a) **Hot path** -- ``BridgeCore.on_frame`` (receive -> decode -> state update) on a recorded
    mixed stream: the plant's traffic to the host, recorded in lockstep (LockstepRunner tap,
    base driving and arm moving, every board frame kind), replayed into a fresh core; best of N
    passes, one thread. Also with the runtime's fan-out hooks on every topic (what
    ``Bridge.subscribe`` adds). Baseline in the same run: cantools ``decode_message`` of the
    same frames (decode only: no E2E, no state). Target >= 150,000 frames/s.
(b) **Command latency** -- API call on this thread -> frame on the virtual bus (the timestamp a
    second python-can virtual bus instance sees; python-can stamps it when ``send`` starts):
    ``Bridge.set_twist`` -> the first WheelCommand carrying the change, and ``Bridge.estop`` ->
    the first EStop frame; median and p99 over calls at random phases. Baseline: ``bus.send`` of
    a frame straight from this thread. The twist is applied by the next periodic WheelCommand,
    so its latency is spread over one WheelCommand period (uniform: median ~T/2, p99 ~T) by
    design; the e-stop is an event frame and goes out as soon as the loop thread runs the call.
(c) **Periodic transmission** -- period error |dt - T| of WheelCommand (10 ms) and ArmSync (8 ms)
    as seen on a receiving virtual bus, p50/p99/max, for the bridge and for python-can's
    ``bus.send_periodic`` (``ThreadBasedCyclicSendTask``, with a ``modifier_callback`` that
    encodes the E2E counter and CRC each time, as these frames need) sending the same two frames
    on another virtual channel. Every phase runs with the same background: the emulated plant on
    its own realtime runner and the bridge driving it (a 20 Hz twist stream), on the same
    virtual bus. Loads: *quiet* (that background only) and *loaded* (plus the MAVLink ground link
    attached to the bridge with a pymavlink ground station on UDP loopback in this process --
    telemetry encoded, sent, parsed -- and ``--busy`` CPU-bound threads decoding CAN frames with
    the codec, a logger's work). Switch intervals: CPython's default (5 ms) and the bridge's
    (0.2 ms; ``sys.setswitchinterval`` is process-wide, so the baseline is also measured with
    it). SCHED_FIFO rows when the process may use it (the loop thread only; for the baseline,
    its two cyclic threads). Phases are interleaved over ``--rounds`` and their samples pooled,
    so slow drifts in the machine's load hit every configuration alike.

Everything runs in one process on python-can's ``virtual`` interface. The machine's load
average is printed, and a *machine reference* runs beside every phase: a separate
single-threaded process sleeping to 10 ms deadlines (no GIL, no work). Its lateness is the floor
the OS scheduler sets at that moment; on a shared machine the tails are the machine's as much as
the code's.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import random
import socket
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _util import best_of, machine, print_table  # noqa: E402

HOT_TARGET = 150_000
P99_TARGET_S = 0.0005


def pct(values, q: float) -> float:
    """Nearest-rank percentile (as the runner's statistics)."""
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def ms(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x * 1e3:.3f}"


def loadavg() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:  # pragma: no cover
        return "?"


# =============================================================================================
# (a) hot path

def record_stream(seconds: float, seed: int = 1):
    """The plant's frames to the host (not the host's own), recorded in lockstep while the
    bridge drives the base and moves the arm."""
    from ammr.bridge.core import BridgeCore
    from ammr.firmware_spec import default_spec
    from ammr.plant_models.plant import RobotPlant
    from ammr.runtime.lockstep import LockstepRunner

    spec = default_spec()
    core = BridgeCore(spec)
    plant = RobotPlant(spec, seed=seed)
    run = LockstepRunner(spec, [core, *plant.nodes], advance=plant.advance)
    rec = []
    run.taps.append(lambda sender, fr: rec.append(fr) if sender != "host" else None)
    run.run_for(0.8)
    core.enable(t_s=run.t_s)
    run.run_for(0.2)
    q0 = core.state().joints.position_rad
    t0 = run.t_s
    k = 0
    while run.t_s < t0 + seconds:
        t = run.t_s - t0
        core.set_twist(0.4 * math.cos(0.5 * t), 0.2, 0.3 * math.sin(0.3 * t), t_s=run.t_s)
        if k % 10 == 0:
            q = list(q0)
            q[0] += 0.3 * math.sin(t)
            q[2] += 0.2 * math.sin(0.7 * t)
            core.set_joint_targets(q, t_s=run.t_s)
        run.run_for(0.02)
        k += 1
    frames = [fr for fr in rec if fr.timestamp_s >= t0]
    return spec, frames


def bench_hot_path(args) -> dict:
    from collections import Counter

    from ammr.bridge.core import TOPICS, BridgeCore

    spec, frames = record_stream(args.stream_seconds, args.seed)
    n = len(frames)
    names = Counter(next((f.family or f.name) for f in spec.frames.values() if f.frame_id == fr.arbitration_id)
                    for fr in frames)
    print(f"(a) stream: {n} frames over {args.stream_seconds:g} s of plant traffic to the host "
          f"({n / args.stream_seconds:.0f} frames/s): " + ", ".join(f"{k} {v}" for k, v in names.most_common()))
    # Fresh cores, built before timing (each compiles its codec); one per pass.
    import queue

    def run_pass(hooked: bool):
        cores = []
        sink: queue.SimpleQueue = queue.SimpleQueue()
        for _ in range(args.repeats):
            c = BridgeCore(spec)
            if hooked:
                for topic in TOPICS:
                    c.subscribe(topic, lambda v, topic=topic: sink.put((topic, v)))
            cores.append(c)
        it = iter(cores)
        checks = []

        def one():
            c = next(it)
            of = c.on_frame
            for fr in frames:
                of(fr)
            checks.append(c.state())
        t = best_of(one, repeats=args.repeats)
        st = checks[-1]
        bad = st.rx.unknown_id + st.rx.bad_dlc + st.rx.decode_errors + st.rx.e2e_crc_errors + st.rx.e2e_seq_errors
        assert bad == 0 and st.rx.frames == n, st.rx
        assert st.odometry is not None and st.joints is not None and st.imu is not None
        return n / t

    core_rate = run_pass(False)
    hooked_rate = run_pass(True)
    db = spec.db
    raw = [(fr.arbitration_id, fr.data) for fr in frames]

    def cantools_pass():
        dm = db.decode_message
        for i, d in raw:
            dm(i, d)
    ct_rate = n / best_of(cantools_pass, repeats=args.repeats)
    return {"n": n, "core": core_rate, "hooked": hooked_rate, "cantools": ct_rate}


# =============================================================================================
# Session: plant + bridge on a virtual bus, an observer, loads

class Session:
    def __init__(self, args) -> None:
        import can

        from ammr.bridge.runtime import Bridge
        from ammr.firmware_spec import default_spec
        from ammr.plant_models.plant import RobotPlant
        from ammr.runtime.canbus import BusConfig, bus_factory
        from ammr.runtime.realtime import RealtimeRunner
        from ammr.protocol.codec import Codec

        self.spec = spec = default_spec()
        tag = f"ammr-bench-{os.getpid()}"
        self.ch, self.ch_base = f"{tag}-a", f"{tag}-b"
        self.plant = RobotPlant(spec, seed=args.seed)
        # The emulated boards stand in for other processors: they get no busy-wait before their
        # wakeups (spin_s=0), which on the robot they would not take from the bridge's CPU time.
        self.prun = RealtimeRunner(self.plant.nodes, {"can0": bus_factory(BusConfig("virtual", self.ch))},
                                   advance=self.plant.advance, name="plant", spin_s=0.0)
        self.bridge = Bridge(BusConfig("virtual", self.ch), spec=spec)
        self.link = self.bridge.add_ground_link("udpin:127.0.0.1:0")
        self.observer = can.Bus(interface="virtual", channel=self.ch)
        self.codec = Codec(spec)   # a listener's (E2E reset per frame)
        self.ids = {name: spec.frame(name).frame_id for name in ("WheelCommand", "ArmSync", "EStop")}
        self.stop = threading.Event()
        self.driver_on = threading.Event()
        self.threads: list[threading.Thread] = []

    def start(self) -> None:
        from ammr.protocol.messages import NodeState

        self.prun.start()
        self.bridge.start()
        b = self.bridge
        deadline = time.monotonic() + 10
        while not all(n.alive for n in b.state().nodes.values()):
            if time.monotonic() > deadline:
                raise SystemExit("the boards did not come up")
            time.sleep(0.02)
        b.enable()
        while not all(n.state == NodeState.OPERATIONAL for n in b.state().nodes.values()):
            if time.monotonic() > deadline:
                raise SystemExit("the boards did not become operational")
            time.sleep(0.02)
        self._spawn(self._driver, "bench-twist")
        self.driver_on.set()
        time.sleep(0.3)

    def _spawn(self, fn, name, *a) -> threading.Thread:
        t = threading.Thread(target=fn, args=a, name=name, daemon=True)
        t.start()
        self.threads.append(t)
        return t

    def _driver(self) -> None:   # a ROS-node-like twist stream at 20 Hz
        k = 0
        while not self.stop.is_set():
            if self.driver_on.is_set():
                try:
                    self.bridge.set_twist(0.3 + 0.1 * math.sin(k / 40), 0.0, 0.2)
                except Exception:  # noqa: BLE001 - e.g. during the e-stop part
                    pass
                k += 1
            self.stop.wait(0.05)

    def drain(self) -> list:
        out = []
        rec = self.observer.recv
        while (m := rec(0)) is not None:
            out.append(m)
        return out

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(5)
        self.bridge.stop()
        self.prun.stop()
        self.observer.shutdown()


class Load:
    """The *loaded* extras: a pymavlink ground station on the bridge's link (UDP loopback, in
    this process) and ``busy`` threads decoding CAN frames with the codec."""

    def __init__(self, session: Session, busy: int, frames) -> None:
        self.s = session
        self.busy = busy
        self.frames = [(fr.arbitration_id, fr.data) for fr in frames]
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []
        self.decoded = 0
        self.telemetry = 0

    def start(self) -> None:
        self.stop.clear()
        self.threads = [threading.Thread(target=self._gcs, name="bench-gcs", daemon=True)]
        self.threads += [threading.Thread(target=self._busy, name=f"bench-busy-{i}", daemon=True)
                         for i in range(self.busy)]
        for t in self.threads:
            t.start()

    def end(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(5)

    def _gcs(self) -> None:
        from pymavlink.dialects.v20 import common as M

        port = self.s.bridge.ground_transport.local_address[1]
        cfg = self.s.link.config
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(0.02)
        mav = M.MAVLink(None, srcSystem=cfg.gcs_sysid, srcComponent=190)
        mav.robust_parsing = True
        next_hb = 0.0
        try:
            while not self.stop.is_set():
                now = time.monotonic()
                if now >= next_hb:
                    sock.sendto(mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav),
                                ("127.0.0.1", port))
                    next_hb = now + 1.0
                try:
                    data = sock.recv(65535)
                except socket.timeout:
                    continue
                self.telemetry += len(mav.parse_buffer(data) or [])
        finally:
            sock.close()

    def _busy(self) -> None:
        from ammr.errors import ProtocolError
        from ammr.protocol.codec import Codec

        codec = Codec(self.s.spec)
        frames = self.frames
        while not self.stop.is_set():
            codec.reset_e2e()
            for i, d in frames:
                try:
                    codec.decode(i, d)
                except ProtocolError:
                    pass
                self.decoded += 1


# =============================================================================================
# (b) latency

def bench_latency(s: Session, args) -> dict:
    import can

    rng = random.Random(args.seed)
    wid, eid = s.ids["WheelCommand"], s.ids["EStop"]
    codec = s.codec
    b = s.bridge
    s.driver_on.clear()
    time.sleep(0.1)

    def fl(m) -> float:
        codec.reset_e2e()
        return codec.decode(m.arbitration_id, bytes(m.data)).speed_fl_rad_s

    def wait_frame(pred, t_from: float, timeout_s: float = 0.2):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = s.observer.recv(0.02)
            if m is not None and m.timestamp >= t_from and pred(m):
                return m
        return None

    # twist -> WheelCommand carrying the change
    twist_lat, twist_call = [], []
    v = 0.30
    b.set_twist(v, 0.0, 0.0)
    time.sleep(0.3)
    s.drain()
    prev = None
    for _ in range(args.latency_samples):
        time.sleep(rng.uniform(0.0, 0.015))
        for m in s.drain():
            if m.arbitration_id == wid:
                prev = fl(m)
        v = 0.31 if v == 0.30 else 0.30
        t0 = time.time()
        b.set_twist(v, 0.0, 0.0)
        t1 = time.time()
        ref = prev
        m = wait_frame(lambda m, ref=ref: m.arbitration_id == wid and (ref is None or abs(fl(m) - ref) > 0.05), t0)
        if m is not None:
            twist_lat.append(m.timestamp - t0)
            twist_call.append(t1 - t0)
            prev = fl(m)
    # e-stop -> the first EStop frame (the call is repeated while latched: each one sends again)
    estop_lat, estop_call = [], []
    s.drain()
    for _ in range(args.latency_samples):
        time.sleep(rng.uniform(0.0, 0.01))
        s.drain()
        t0 = time.time()
        b.estop(why="bench")
        t1 = time.time()
        m = wait_frame(lambda m: m.arbitration_id == eid, t0)
        if m is not None:
            estop_lat.append(m.timestamp - t0)
            estop_call.append(t1 - t0)
    # baseline: bus.send from this thread (an ID nobody uses)
    direct = []
    bus = can.Bus(interface="virtual", channel=s.ch)
    try:
        for _ in range(args.latency_samples):
            time.sleep(rng.uniform(0.0, 0.005))
            s.drain()
            t0 = time.time()
            bus.send(can.Message(arbitration_id=0x7F0, data=b"\x00" * 8, is_extended_id=False))
            m = wait_frame(lambda m: m.arbitration_id == 0x7F0, t0)
            if m is not None:
                direct.append(m.timestamp - t0)
    finally:
        bus.shutdown()
    # back to normal: release the e-stop, enable, the twist stream resumes
    from ammr.protocol.messages import NodeState

    b.clear_estop()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        nodes = b.state(max_age_s=0).nodes.values()
        if all(n.state == NodeState.PRE_OPERATIONAL for n in nodes if n.name != "sensor"):
            break
        time.sleep(0.02)
    b.enable()
    while time.monotonic() < deadline and not all(n.state == NodeState.OPERATIONAL
                                                  for n in b.state(max_age_s=0).nodes.values()):
        time.sleep(0.02)
    s.driver_on.set()
    time.sleep(0.3)
    return {"twist": twist_lat, "twist_call": twist_call, "estop": estop_lat, "estop_call": estop_call,
            "direct": direct, "period": s.spec.frame("WheelCommand").period_s}


# =============================================================================================
# (c) periodic transmission

def period_errors(stamps: list[float], period: float) -> tuple[list[float], int]:
    errs, missed = [], 0
    for a, b in zip(stamps, stamps[1:]):
        dt = b - a
        if dt > 1.5 * period:
            missed += round(dt / period) - 1
        errs.append(abs(dt - period))
    return errs, missed


class Baseline:
    """python-can's send_periodic for WheelCommand and ArmSync on channel ``ch``, each frame
    re-encoded (new E2E counter + CRC) by the modifier callback, as the bridge's frames are."""

    def __init__(self, spec, ch: str) -> None:
        import can

        from ammr.protocol.codec import Codec
        from ammr.protocol.messages import ArmSync, WheelCommand

        self.codec = Codec(spec)
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.observer = can.Bus(interface="virtual", channel=ch)
        self.spec = spec
        self.tasks = []
        self._wheel = WheelCommand(3.9, 3.9, 3.9, 3.9)
        self._sync = ArmSync(0, 0x3F)
        self.msgs = {}
        for name, m in (("WheelCommand", self._wheel), ("ArmSync", self._sync)):
            i, d = self.codec.encode(m)
            self.msgs[name] = can.Message(arbitration_id=i, data=d, is_extended_id=False)

    def _mod(self, which):
        enc = self.codec.encode

        def mod(msg):
            msg.data = bytearray(enc(which)[1])
        return mod

    def start(self, fifo: int | None = None) -> None:
        self.observer_drain()
        self.tasks = [self.bus.send_periodic(self.msgs["WheelCommand"], self.spec.frame("WheelCommand").period_s,
                                             modifier_callback=self._mod(self._wheel)),
                      self.bus.send_periodic(self.msgs["ArmSync"], self.spec.frame("ArmSync").period_s,
                                             modifier_callback=self._mod(self._sync))]
        if fifo is not None:
            for t in self.tasks:
                os.sched_setscheduler(t.thread.native_id, os.SCHED_FIFO, os.sched_param(fifo))

    def end(self) -> None:
        for t in self.tasks:
            t.stop()
        for t in self.tasks:
            t.thread.join(2)
        self.tasks = []

    def observer_drain(self) -> list:
        out = []
        while (m := self.observer.recv(0)) is not None:
            out.append(m)
        return out

    def close(self) -> None:
        self.end()
        self.bus.shutdown()
        self.observer.shutdown()


_REFERENCE = r"""
import sys, time
T = float(sys.argv[1])
nxt = time.monotonic() + T
while True:
    d = nxt - time.monotonic()
    if d > 0:
        time.sleep(d)
    late = time.monotonic() - nxt
    sys.stdout.write(f"{time.time():.6f} {late:.7f}\n")
    sys.stdout.flush()
    nxt += T
    while nxt < time.monotonic():
        nxt += T
"""


class Reference:
    """The machine's own wake-up noise: a separate, single-threaded Python process sleeping to
    10 ms deadlines (no GIL contention, no work). Its lateness during a phase is the floor the OS
    scheduler sets on this machine at that moment."""

    def __init__(self, period_s: float) -> None:
        import subprocess

        self.proc = subprocess.Popen([sys.executable, "-c", _REFERENCE, str(period_s)], stdout=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL, text=True)
        self.samples: list[tuple[float, float]] = []
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            t, late = line.split()
            self.samples.append((float(t), float(late)))

    def between(self, t0: float, t1: float) -> list[float]:
        return [late for t, late in list(self.samples) if t0 <= t < t1]

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(5)
        self.thread.join(5)
        self.proc.stdout.close()


def fifo_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (AttributeError, OSError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def bench_periodic(s: Session, load: Load, args) -> list[dict]:
    from ammr.bridge.runtime import DEFAULT_SWITCH_INTERVAL_S

    spec = s.spec
    base = Baseline(spec, s.ch_base)
    periods = {n: spec.frame(n).period_s for n in ("WheelCommand", "ArmSync")}
    fifo = fifo_allowed() and not args.no_fifo
    phases = []
    for loaded in (False, True):
        phases += [(loaded, "bridge", DEFAULT_SWITCH_INTERVAL_S, False),
                   (loaded, "send_periodic", 0.005, False),
                   (loaded, "send_periodic", DEFAULT_SWITCH_INTERVAL_S, False)]
        if loaded:
            phases.insert(len(phases) - 2, (loaded, "bridge", 0.005, False))
            if fifo:
                phases += [(loaded, "bridge", DEFAULT_SWITCH_INTERVAL_S, True),
                           (loaded, "send_periodic", DEFAULT_SWITCH_INTERVAL_S, True)]
    pooled = {p: {"WheelCommand": [], "ArmSync": [], "missed": 0, "wake": [], "load": [], "ref": []} for p in phases}
    runner = s.bridge.runner
    ref = Reference(periods["WheelCommand"])
    try:
        for rnd in range(args.rounds):
            for ph in phases:
                loaded, who, si, rt = ph
                if loaded:
                    load.start()
                sys.setswitchinterval(si)
                if who == "bridge" and rt:
                    runner.call(lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50)))
                if who == "send_periodic":
                    base.start(50 if rt else None)
                time.sleep(0.3)                       # settle
                s.drain()
                base.observer_drain()
                late0 = len(runner.wake_errors_s())
                stamps = {n: [] for n in periods}
                t_wall0 = time.time()
                t_end = time.monotonic() + args.seconds
                while time.monotonic() < t_end:
                    time.sleep(0.25)
                    msgs = s.drain() if who == "bridge" else base.observer_drain()
                    if who == "send_periodic":
                        s.drain()
                    for m in msgs:
                        for n in periods:
                            if m.arbitration_id == s.ids[n]:
                                stamps[n].append(m.timestamp)
                if who == "bridge":
                    w = runner.wake_errors_s()
                    pooled[ph]["wake"] += w[late0:] if len(w) > late0 else w[-int(args.seconds * 200):]
                pooled[ph]["ref"] += ref.between(t_wall0, time.time())
                if who == "send_periodic":
                    base.end()
                if who == "bridge" and rt:
                    runner.call(lambda: os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)))
                sys.setswitchinterval(DEFAULT_SWITCH_INTERVAL_S)
                if loaded:
                    load.end()
                for n, period in periods.items():
                    errs, missed = period_errors(stamps[n], period)
                    pooled[ph][n] += errs
                    pooled[ph]["missed"] += missed
                pooled[ph]["load"].append(loadavg().split()[0])
                print(f"  round {rnd + 1}/{args.rounds} {'loaded' if loaded else 'quiet '} {who:13s} "
                      f"switch {si * 1e3:.1f} ms{' FIFO' if rt else ''}: WheelCommand p99 "
                      f"{ms(pct(period_errors(stamps['WheelCommand'], periods['WheelCommand'])[0], 0.99))} ms, "
                      f"{len(stamps['WheelCommand'])} frames; load {loadavg()}", flush=True)
    finally:
        base.close()
        ref.close()
    rows = []
    for ph, d in pooled.items():
        loaded, who, si, rt = ph
        rows.append({"loaded": loaded, "who": who, "si": si, "rt": rt, "wheel": d["WheelCommand"],
                     "arm": d["ArmSync"], "missed": d["missed"], "wake": d["wake"], "load": d["load"],
                     "ref": d["ref"]})
    return rows


# =============================================================================================

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds per periodic-transmission phase (default 4)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the phases, pooled (default 3)")
    ap.add_argument("--busy", type=int, default=1, help="CPU-bound decoding threads in the loaded phases (default 1)")
    ap.add_argument("--repeats", type=int, default=7, help="hot-path passes; the best is kept (default 7)")
    ap.add_argument("--stream-seconds", type=float, default=4.0, help="seconds of recorded plant traffic (default 4)")
    ap.add_argument("--latency-samples", type=int, default=200, help="calls per latency measurement (default 200)")
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: a, b, c")
    ap.add_argument("--no-fifo", action="store_true", help="no SCHED_FIFO rows even where allowed")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    skip = {p.strip() for p in args.skip.split(",") if p.strip()}
    import logging

    logging.basicConfig(level=logging.ERROR)

    print(f"bench/bridge.py on {machine()}; {datetime.datetime.now().isoformat(timespec='seconds')}; "
          f"load average {loadavg()}")
    summary: dict = {}
    frames = None
    if "a" not in skip or "c" not in skip:
        _, frames = record_stream(args.stream_seconds, args.seed)
    if "a" not in skip:
        hp = bench_hot_path(args)
        summary["hot"] = hp
        print()
        print_table([("BridgeCore.on_frame (receive -> decode -> state)", "frames/s", "vs cantools", "vs target"),
                     ("core, no subscribers", f"{hp['core']:,.0f}", f"{hp['core'] / hp['cantools']:.2f}x",
                      f"{hp['core'] / HOT_TARGET:.2f}x"),
                     ("core + fan-out hooks on every topic", f"{hp['hooked']:,.0f}",
                      f"{hp['hooked'] / hp['cantools']:.2f}x", f"{hp['hooked'] / HOT_TARGET:.2f}x"),
                     ("baseline: cantools decode_message (no E2E, no state)", f"{hp['cantools']:,.0f}", "1.00x",
                      f"{hp['cantools'] / HOT_TARGET:.2f}x")])
        print(f"target >= {HOT_TARGET:,} frames/s; a saturated 1 Mbit/s bus is ~9,000 frames/s: "
              f"{hp['core'] / 9000:.0f}x headroom")
    if skip >= {"b", "c"}:
        return 0
    s = Session(args)
    load = Load(s, args.busy, frames or [])
    try:
        s.start()
        if "b" not in skip:
            lat = bench_latency(s, args)
            summary["lat"] = lat
            print()
            T = lat["period"]
            print_table([("(b) API call -> frame on the bus", "n", "median ms", "p99 ms", "max ms",
                          "call returns (median/p99 ms)"),
                         ("Bridge.set_twist -> WheelCommand", str(len(lat["twist"])), ms(pct(lat["twist"], 0.5)),
                          ms(pct(lat["twist"], 0.99)), ms(max(lat["twist"], default=math.nan)),
                          f"{ms(pct(lat['twist_call'], 0.5))} / {ms(pct(lat['twist_call'], 0.99))}"),
                         ("Bridge.estop -> EStop", str(len(lat["estop"])), ms(pct(lat["estop"], 0.5)),
                          ms(pct(lat["estop"], 0.99)), ms(max(lat["estop"], default=math.nan)),
                          f"{ms(pct(lat['estop_call'], 0.5))} / {ms(pct(lat['estop_call'], 0.99))}"),
                         ("baseline: bus.send from the caller", str(len(lat["direct"])), ms(pct(lat["direct"], 0.5)),
                          ms(pct(lat["direct"], 0.99)), ms(max(lat["direct"], default=math.nan)), "")])
            print(f"The twist waits for the next periodic WheelCommand (T = {T * 1e3:g} ms): expected median ~T/2 = "
                  f"{T * 500:g} ms, p99 ~T; the e-stop is an event frame sent as soon as the loop runs the call "
                  f"({pct(lat['estop'], 0.5) / max(pct(lat['direct'], 0.5), 1e-9):.1f}x a direct bus.send in the "
                  "median).")
        if "c" not in skip:
            print()
            print(f"(c) periodic transmission: {args.rounds} round(s) x {args.seconds:g} s per phase, "
                  f"{args.busy} busy thread(s) when loaded")
            rows = bench_periodic(s, load, args)
            summary["periodic"] = rows
            print()
            table = [("load", "sender", "switch", "FIFO", "WheelCommand p50/p99/max ms", "ArmSync p50/p99/max ms",
                      "missed", "loop wake p99 ms", "machine ref p50/p99 ms")]
            for r in rows:
                table.append(("loaded" if r["loaded"] else "quiet", r["who"], f"{r['si'] * 1e3:.1f} ms",
                              "yes" if r["rt"] else "no",
                              f"{ms(pct(r['wheel'], 0.5))} / {ms(pct(r['wheel'], 0.99))} / "
                              f"{ms(max(r['wheel'], default=math.nan))}",
                              f"{ms(pct(r['arm'], 0.5))} / {ms(pct(r['arm'], 0.99))} / "
                              f"{ms(max(r['arm'], default=math.nan))}", str(r["missed"]),
                              ms(pct(r["wake"], 0.99)) if r["who"] == "bridge" else "",
                              f"{ms(pct(r['ref'], 0.5))} / {ms(pct(r['ref'], 0.99))}"))
            print_table(table)

            def find(loaded, who, si, rt=False):
                for r in rows:
                    if (r["loaded"], r["who"], r["si"], r["rt"]) == (loaded, who, si, rt):
                        return r
                return None
            from ammr.bridge.runtime import DEFAULT_SWITCH_INTERVAL_S as SI
            print()
            for loaded in (False, True):
                ours = find(loaded, "bridge", SI)
                for bsi in (0.005, SI):
                    bl = find(loaded, "send_periodic", bsi)
                    if ours and bl:
                        for n, key in (("WheelCommand", "wheel"), ("ArmSync", "arm")):
                            a, b_ = pct(ours[key], 0.99), pct(bl[key], 0.99)
                            print(f"{'loaded' if loaded else 'quiet '}: {n:12s} p99 bridge {ms(a)} ms, send_periodic "
                                  f"(switch {bsi * 1e3:.1f} ms) {ms(b_)} ms: send_periodic/bridge = "
                                  f"{b_ / a if a > 0 else math.inf:.2f} (> 1: the bridge is tighter)")
            ours = find(True, "bridge", SI)
            if ours:
                p = max(pct(ours["wheel"], 0.99), pct(ours["arm"], 0.99))
                verdict = "met" if p <= P99_TARGET_S else f"NOT met: {ms(p)} ms, {p / P99_TARGET_S:.1f}x the target"
                print(f"target p99 <= {P99_TARGET_S * 1e3:g} ms under load (bridge, default settings): {verdict}")
            print(f"decoded by the busy thread(s): {load.decoded:,} frames; telemetry messages parsed by the GCS: "
                  f"{load.telemetry}")
    finally:
        s.close()
    print(f"load average at the end: {loadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
