"""The plant and the bridge as two processes on vcan0: how much of the plant's traffic the bridge
takes in, with the bus read by the loop thread itself (``--reader loop``: select, one system call
per frame, a poll's frames in one sendmmsg) and by a reader thread (``--reader thread``, the
baseline: python-can's recv and a thread switch per burst), in the same run, interleaved.

Run it on a kernel with vcan0: ``ammr kernel run -- python bench/rx_modes.py`` (user-mode Linux:
label the figures), or directly where the host has vcan0. Prints frames/s received by the bridge
per round and the ratio of the means.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time


def _bridge_rx(mode: str, seconds: float, channel: str, startup_s: float) -> float:
    plant = subprocess.Popen([sys.executable, "-m", "ammr", "plant", "-i", "socketcan", "-c", channel,
                              "--status", "off", "--reader", mode], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        time.sleep(startup_s)   # the plant's imports (seconds in a user-mode kernel); --enable waits for the boards
        out = subprocess.run([sys.executable, "-m", "ammr", "bridge", "-i", "socketcan", "-c", channel, "--enable",
                              "--duration", str(seconds), "--status", "off", "--reader", mode],
                             capture_output=True, text=True, timeout=seconds + 120)
        m = re.search(r"stopped after ([\d.]+) s.*?rx (\d+) tx (\d+)", out.stderr)
        if not m:
            raise SystemExit(f"bridge output not understood:\n{out.stderr[-2000:]}")
        return int(m.group(2)) / float(m.group(1))
    finally:
        plant.terminate()
        plant.wait(30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--startup", type=float, default=3.0, help="seconds given the plant to start")
    args = ap.parse_args()
    res: dict[str, list[float]] = {"loop": [], "thread": []}
    for r in range(args.rounds):
        for mode in ("loop", "thread"):
            res[mode].append(_bridge_rx(mode, args.seconds, args.channel, args.startup))
            print(f"round {r + 1}: --reader {mode:6s} bridge rx {res[mode][-1]:7.0f} frames/s", flush=True)
    mean = {k: sum(v) / len(v) for k, v in res.items()}
    print(f"mean: loop {mean['loop']:.0f} frames/s, thread {mean['thread']:.0f} frames/s, "
          f"ratio {mean['loop'] / mean['thread']:.2f} (the plant sends ~1,212 frames/s)")


if __name__ == "__main__":
    main()
