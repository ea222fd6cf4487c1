"""What a crash of ``ammr bridge --record`` loses: ``kill -9`` at random moments, then how much
of the session before the kill is missing from the file.

Each run starts the emulated plant (``ammr plant --serve``, the demo's traffic: ~2,200
frames/s) -- and for "remote-flood" a flood process on the same served bus topping it up to
``--flood`` frames/s; "saturated" and "recorder-flood" run in one process, see SATURATED and
RECORDER_FLOOD -- then ``ammr bridge --interface remote ... --record FILE --enable
--twist``, waits a random time, sends SIGKILL and reads the file as a crashed file is read (mcap's
streaming reader, up to where it breaks off).

Loss = the kill's wall-clock time - the wall-clock time of the newest message in the file (its
runner time, put on the wall clock with the ``ammr.clock`` record the bridge writes once its
runner runs). Also checked: the file still replays (``ammr.bridge`` metadata present)
and its CAN frames decode.

    python bench/crash_loss.py                      # 5 kills each: demo, recorder-flood, saturated, quiet
    python bench/crash_loss.py --kills 2 --modes demo
    python bench/crash_loss.py --can-layout batch   # the raw frames batched (loss: the newest frame)
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

FLOOD = r"""
import sys, time, can
url, rate = sys.argv[1], float(sys.argv[2])
bus = can.Bus(interface="remote", channel=url)
# An ID the spec does not use: the bridge counts it as unknown, records it, and ignores it.
msg = can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False)
t0 = time.monotonic(); n = 0
while True:
    bus.send(msg); n += 1
    if n % 50 == 0:
        d = t0 + n / rate - time.monotonic()
        if d > 0:
            time.sleep(d)
"""


# The saturated bus: python-can-remote does not carry ~9,000 frames/s between processes here
# (~3,000 got through), so this runs the same Bridge class ``ammr bridge`` runs, recording
# through the same Bridge.record path, with the emulated plant and a flood thread on one
# python-can virtual bus in one process (the process that is killed).
SATURATED = r"""
import sys, threading, time, can
from ammr.bridge.runtime import Bridge
from ammr.firmware_spec import default_spec
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.realtime import RealtimeRunner
path, rate, layout = sys.argv[1], float(sys.argv[2]), sys.argv[3]
spec = default_spec()
name = "crash-saturated"
plant = RobotPlant(spec, seed=0)
prun = RealtimeRunner(plant.nodes, {"can0": lambda: can.Bus(interface="virtual", channel=name)},
                      advance=plant.advance, name="plant")
bridge = Bridge(lambda: can.Bus(interface="virtual", channel=name), spec=spec)
bridge.record(path, can_layout=layout)
prun.start(); bridge.start()
def flood():
    bus = can.Bus(interface="virtual", channel=name)
    msg = can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False)
    t0 = time.monotonic(); n = 0
    while True:
        bus.send(msg); n += 1
        if n % 50 == 0:
            d = t0 + n / rate - time.monotonic()
            if d > 0:
                time.sleep(d)
threading.Thread(target=flood, daemon=True).start()
t_end = time.monotonic() + 10
while time.monotonic() < t_end:
    nodes = bridge.state().nodes.values()
    if nodes and all(n.alive for n in nodes):
        break
    time.sleep(0.05)
bridge.enable()
print("ammr bridge: running", flush=True)
while True:
    bridge.set_twist(0.2, 0.0, 0.1)
    time.sleep(0.1)
"""


# A saturated bus at the recorder: neither python-can-remote (~3,000 frames/s between processes)
# nor the in-process virtual bus above (0.4-5.2 k/s: every frame is delivered to every bus
# instance and read by the bridge's reader thread, in Python, on a loaded 2-core box) carries
# 9,000 frames/s here. What a kill loses depends on the recording path, so this one feeds that
# path at the saturated rate: the same Bridge with the plant on a virtual bus (the demo's
# traffic, ~2,200 frames/s, recorded as ammr bridge --record records it), and a flood thread
# that hands ``--flood`` more frames/s, stamped with the runner's clock, to the recording queue
# the bridge's receive path feeds (``_Recording.rx``: what the port calls for every frame the core
# receives). The queue, the recording thread, the chunks and the disk see a saturated bus.
RECORDER_FLOOD = SATURATED.replace(
    "    bus = can.Bus(interface=\"virtual\", channel=name)\n", "    from ammr.protocol.frame import Frame\n"
).replace(
    "    msg = can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False)\n",
    "    rec = bridge._recording\n    data = bytes(8)\n"
).replace(
    "        bus.send(msg); n += 1\n", "        rec.rx(Frame(0x7F0, data, bridge.t_s, \"can0\")); n += 1\n"
)
assert RECORDER_FLOOD != SATURATED and "bus.send" not in RECORDER_FLOOD.split("def flood")[1]


def _ammr(*args: str) -> list[str]:
    return [sys.executable, "-m", "ammr.tools.cli", *args]


def _read_line(proc: subprocess.Popen, prefix: str, timeout_s: float) -> str:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                raise RuntimeError(f"{proc.args!r} exited {proc.returncode} before printing {prefix!r}")
            continue
        if prefix in line:
            return line
    raise RuntimeError(f"no {prefix!r} from {proc.args!r} within {timeout_s} s")


def crash_once(mode: str, rng: random.Random, workdir: Path, flood_hz: float, run_s: tuple[float, float],
               layout: str = "frames") -> dict:
    """One kill. ``mode``: "quiet" (``ammr bridge`` alone on a virtual bus: its own ~10 frames/s),
    "demo" (``ammr bridge`` + ``ammr plant --serve``), "remote-flood" (the same + a flood process
    on the served bus: what python-can-remote carries) or "saturated" (see SATURATED)."""
    from ammr.bridge.log_reader import LogFile, iter_can_frames

    path = workdir / f"crash-{mode}-{rng.randrange(1 << 30)}.mcap"
    procs: list[subprocess.Popen] = []
    try:
        if mode in ("saturated", "recorder-flood"):
            script = SATURATED if mode == "saturated" else RECORDER_FLOOD
            bridge = subprocess.Popen([sys.executable, "-c", script, str(path), str(flood_hz), layout],
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        elif mode == "quiet":
            bus = ["--interface", "virtual", "--channel", f"q{os.getpid()}"]
        else:
            plant = subprocess.Popen(_ammr("plant", "--serve", "127.0.0.1:0", "--status", "off"), stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True)
            procs.append(plant)
            line = _read_line(plant, "ws://", 30)
            url = line[line.index("ws://"):].split()[0].rstrip(")").rstrip(",")
            bus = ["--interface", "remote", "--channel", url]
            if mode == "remote-flood":
                procs.append(subprocess.Popen([sys.executable, "-c", FLOOD, url, str(flood_hz)],
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        if mode not in ("saturated", "recorder-flood"):
            extra = [] if mode == "quiet" else ["--enable", "--twist", "0.2,0,0.1"]
            bridge = subprocess.Popen(_ammr("bridge", *bus, "--record", str(path), "--can-layout", layout, "--status",
                                            "off", *extra),
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs.append(bridge)
        _read_line(bridge, "ammr bridge: running", 30)
        time.sleep(rng.uniform(*run_s))
        kill_ns = time.time_ns()
        bridge.send_signal(signal.SIGKILL)
        bridge.wait()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.kill()
                p.wait()
    with LogFile(path) as log:
        last = None
        n = rx = 0
        rx_times = []
        for _, ch, msg, _ in log.messages(decode=False):
            n += 1
            if ch.topic.endswith("/rx"):
                rx += 1
                rx_times.append(msg.log_time)
            last = msg.log_time if last is None else max(last, msg.log_time)
        if layout == "batch":             # a batch's log time is its first frame's: count the frames
            rx = 0
            for fr in iter_can_frames(log):
                last = fr.log_time_ns if last is None else max(last, fr.log_time_ns)
                if fr.direction == "rx":
                    rx += 1
                    rx_times.append(fr.log_time_ns)
        # The bus rate the bridge saw: rx frames in the last 2 s of the file.
        rate = sum(1 for t in rx_times if t > last - 2_000_000_000) / 2.0 if rx_times else 0.0
        replays = "ammr.bridge" in log.metadata
        clock = log.metadata.get("ammr.clock")
        if clock is not None and last is not None:   # the log time on the wall clock (see the docstring)
            last += int(clock["runner_t0_unix_ns"]) - log.t0_ns
        finished = log.finished
    size = path.stat().st_size
    path.unlink()
    return {"mode": mode, "loss_s": (kill_ns - last) / 1e9 if last is not None else float("inf"), "messages": n,
            "rx": rx, "rx_hz": rate, "bytes": size, "replays": replays, "finished": finished}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=5, help="kills per mode (default 5)")
    ap.add_argument("--modes", default="demo,recorder-flood,saturated,quiet",
                    help="comma-separated: demo, recorder-flood, saturated, quiet, remote-flood")
    ap.add_argument("--flood", type=float, default=6800.0,
                    help="frames/s the flood adds to the plant's ~2,200 (default 6800: ~9,000 in all)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--run", default="3,8", help="random time before the kill, MIN,MAX seconds (default 3,8)")
    ap.add_argument("--can-layout", choices=("frames", "batch"), default="frames",
                    help="the recorder's raw-frame layout (default frames)")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    lo, hi = (float(x) for x in args.run.split(","))
    print(f"ammr bridge --record --can-layout {args.can_layout}, kill -9 after U({lo:g}, {hi:g}) s; loss = kill time - "
          "newest message's (batched: frame's) time")
    worst = 0.0
    with tempfile.TemporaryDirectory() as d:
        for mode in args.modes.split(","):
            rows = [crash_once(mode, rng, Path(d), args.flood, (lo, hi), args.can_layout) for _ in range(args.kills)]
            for r in rows:
                print(f"  {mode:<14} loss {r['loss_s']:6.3f} s  {r['messages']:7d} msgs ({r['rx_hz']:5.0f} rx frames/s) "
                      f"{r['bytes'] / 1024:8.1f} KiB  replay metadata {'yes' if r['replays'] else 'NO'}")
            losses = [r["loss_s"] for r in rows]
            worst = max(worst, *losses)
            print(f"  {mode}: max loss {max(losses):.3f} s, mean {sum(losses) / len(losses):.3f} s "
                  f"({'<= 1 s: met' if max(losses) <= 1.0 else '> 1 s: NOT met'})")
    return 0 if worst <= 1.0 else 1


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    raise SystemExit(main())
