"""The plant and the bridge as two processes on vcan0, and what they cost the kernel's CPU.

Run it on a kernel with vcan0: ``ammr kernel run --rt 20 -- python bench/uml_load.py`` (user-mode
Linux: one virtual CPU, a ptrace round trip per system call -- label the figures), or directly
where the host has vcan0. The plant (``ammr plant``) runs alone first (``--alone`` seconds), then
with the bridge (``ammr bridge --enable --twist``, which also streams the arm's joint set) beside
it. Per phase it prints the frames/s each process sends and receives (from their status lines),
the CPU each process used (``/proc/PID/stat``: user + system, ms per s of wall time), the CPU per
frame handled (rx + tx), the CPU left idle (``/proc/stat``), and the E2E rejects.

A bus that carries everything needs the plant's 1,212 frames/s out and the host's ~985 in
(``ammr spec``); a process "keeps up" when its tx rate is its spec rate.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import threading
import time

TICK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> list[str]:
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().rsplit(")", 1)[1].split()


def _cpu_s(pid: int) -> float:
    parts = _stat(pid)
    return (int(parts[11]) + int(parts[12])) / TICK     # utime, stime (fields 14, 15)


def _faults(pid: int) -> int:
    return int(_stat(pid)[7])     # minflt (field 10)


def _idle_s() -> float:
    with open("/proc/stat") as fh:
        cpu = fh.readline().split()[1:]
    return (int(cpu[3]) + int(cpu[4])) / TICK     # idle + iowait


class _Lines(threading.Thread):
    def __init__(self, stream) -> None:
        super().__init__(daemon=True)
        self.stream, self.lines = stream, []

    def run(self) -> None:
        for line in self.stream:
            self.lines.append((time.monotonic(), line.rstrip()))


def _rates(lines, t_from: float) -> tuple[float, float, str]:
    """The last status line after ``t_from``: (rx/s, tx/s, the line)."""
    for t, line in reversed(lines):
        m = re.search(r"rx (\d+)/s tx (\d+)/s", line)
        if m and t >= t_from:
            return float(m.group(1)), float(m.group(2)), line
    return float("nan"), float("nan"), ""


def _sample(pids: dict[str, int], seconds: float) -> dict[str, float]:
    c0 = {k: _cpu_s(p) for k, p in pids.items()}
    f0 = {k: _faults(p) for k, p in pids.items()}
    i0, w0 = _idle_s(), time.monotonic()
    time.sleep(seconds)
    c1 = {k: _cpu_s(p) for k, p in pids.items()}
    f1 = {k: _faults(p) for k, p in pids.items()}
    i1, w1 = _idle_s(), time.monotonic()
    out = {k: (c1[k] - c0[k]) / (w1 - w0) for k in pids}
    out.update({f"{k}_faults": (f1[k] - f0[k]) / (w1 - w0) for k in pids})
    out["idle"] = (i1 - i0) / (w1 - w0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--alone", type=float, default=8.0, help="seconds of the plant alone (sampled after startup)")
    ap.add_argument("--together", type=float, default=12.0, help="seconds of plant + bridge (sampled)")
    ap.add_argument("--startup", type=float, default=6.0, help="seconds given each process to start")
    ap.add_argument("--reader", default=None, choices=("loop", "thread"), help="passed to both processes")
    ap.add_argument("--bridge-args", default="", help="more options for ammr bridge (one string)")
    args = ap.parse_args()
    extra = ["--reader", args.reader] if args.reader else []
    py = sys.executable
    plant = subprocess.Popen([py, "-m", "ammr", "plant", "-i", "socketcan", "-c", args.channel, "--status", "lines",
                              *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pl = _Lines(plant.stderr)
    pl.start()
    bridge = None
    try:
        time.sleep(args.startup)
        t = time.monotonic()
        cpu = _sample({"plant": plant.pid}, args.alone)
        time.sleep(5.5)   # one more status line, over the sampled window
        rx, tx, _ = _rates(pl.lines, t + args.alone)
        print(f"plant alone: tx {tx:.0f}/s rx {rx:.0f}/s | CPU plant {cpu['plant'] * 1e3:.0f} ms/s "
              f"({cpu['plant'] / max(tx + rx, 1) * 1e6:.0f} us/frame) | idle {cpu['idle'] * 1e3:.0f} ms/s | page faults/s "
              f"{cpu['plant_faults']:.0f}", flush=True)
        dur = args.startup + args.together + 12
        bridge = subprocess.Popen([py, "-m", "ammr", "bridge", "-i", "socketcan", "-c", args.channel, "--enable",
                                   "--twist", "0.2,0,0", "--duration", str(dur), "--status", "lines",
                                   "--status-interval", "2", *extra, *args.bridge_args.split()],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        bl = _Lines(bridge.stderr)
        bl.start()
        time.sleep(args.startup + 2)
        t = time.monotonic()
        cpu = _sample({"plant": plant.pid, "bridge": bridge.pid}, args.together)
        time.sleep(5.5)
        prx, ptx, pline = _rates(pl.lines, t + args.together)
        brx, btx, bline = _rates(bl.lines, t + args.together - 2)
        print(f"together: plant tx {ptx:.0f}/s rx {prx:.0f}/s, bridge rx {brx:.0f}/s tx(loop) {btx:.0f}/s | CPU plant "
              f"{cpu['plant'] * 1e3:.0f} ms/s ({cpu['plant'] / max(ptx + prx, 1) * 1e6:.0f} us/frame), bridge "
              f"{cpu['bridge'] * 1e3:.0f} ms/s ({cpu['bridge'] / max(brx + btx, 1) * 1e6:.0f} us/frame) | "
              f"idle {cpu['idle'] * 1e3:.0f} ms/s | page faults/s plant {cpu['plant_faults']:.0f} bridge "
              f"{cpu['bridge_faults']:.0f}", flush=True)
        print(f"  plant:  {pline}\n  bridge: {bline}", flush=True)
    finally:
        for p in (bridge, plant):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()


if __name__ == "__main__":
    main()
