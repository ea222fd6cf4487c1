"""The dead man's handle, tested the same way for every kernel-timed cycle (tests/test_bcm.py:
WheelCommand; tests/test_bcm_set.py: the arm's joint set).

A child process drives a cycle on vcan0 (it prints ``driving <count>`` once it has started, then
renews for ever); the test stops it (SIGSTOP) or kills it (SIGKILL) and counts the cycle's
frames after the signal: at most ``count`` more (+1 in flight) when stopped, none once the
process is gone, so the board's watchdog fires within two of its timeouts of the signal.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from ammr.runtime.canbus import BusConfig, close_bus, open_bus

VCAN = BusConfig("socketcan", "vcan0")


def listen(bus: can.BusABC, seconds: float, ids: set[int]) -> list[tuple[float, int, bytes]]:
    """(kernel stamp, ID, data) of every frame with one of ``ids`` seen for ``seconds``."""
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id in ids:
            out.append((m.timestamp, m.arbitration_id, bytes(m.data)))
    return out


def check_signal_ends_the_cycle(child_source: str, tmp_path: Path, sig: int, frame) -> None:
    """Run ``child_source``, check it sends ``frame`` (a spec frame: id, period, timeout), send
    ``sig``, and check what the kernel sends after it (module docstring)."""
    listener = open_bus(VCAN)
    script = tmp_path / "sender.py"
    script.write_text(child_source)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        word, count_text = proc.stdout.readline().split()
        assert word == "driving"
        count = int(count_text)
        # the count itself keeps a hung sender's frames inside the board's watchdog
        assert count * frame.period_s <= frame.timeout_s - frame.period_s + 1e-9
        assert len(listen(listener, 0.5, {frame.frame_id})) >= 20      # it is sending
        while listener.recv(0) is not None:
            pass
        t_sig = time.time()
        os.kill(proc.pid, sig)
        if sig == signal.SIGKILL:
            proc.wait(10)      # (the kernel closes the sockets as the process dies: from then on, nothing)
            t_sig = time.time()
        after = [t for t, _, _ in listen(listener, 0.6, {frame.frame_id}) if t >= t_sig]
        limit = 1 if sig == signal.SIGKILL else count + 1   # (+1: a frame in flight at the signal)
        assert len(after) <= limit, (sig, [round(t - t_sig, 4) for t in after])
        if after:
            assert after[-1] - t_sig <= limit * frame.period_s + 0.01
        t_last = after[-1] if after else t_sig
        assert t_last + frame.timeout_s - t_sig <= frame.timeout_s * 2 + 0.01
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()
        close_bus(listener)
