"""``python -m ammr <command> ...`` as a child process for the CLI tests: stdout and stderr read
by two threads (joined in close()), every line also queued for :meth:`AmmrProcess.wait_for_line`."""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
import time


class AmmrProcess:
    def __init__(self, command: str, *args: str) -> None:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
            env.pop(var, None)
        self.proc = subprocess.Popen([sys.executable, "-m", "ammr", command, *args], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._threads = [threading.Thread(target=self._pump, args=(self.proc.stdout, self.stdout), daemon=True),
                         threading.Thread(target=self._pump, args=(self.proc.stderr, self.stderr), daemon=True)]
        for t in self._threads:
            t.start()

    def _pump(self, stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)
            self.lines.put(line)

    def output(self) -> str:
        return f"stdout={''.join(self.stdout)!r} stderr={''.join(self.stderr)!r}"

    def wait_for_line(self, pattern: re.Pattern, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.05)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            m = pattern.search(line)
            if m:
                return m
        self.close()
        raise AssertionError(f"no line matching {pattern.pattern!r} within {timeout_s} s; {self.output()}")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)
        for t in self._threads:
            t.join(5)
        self.proc.stdout.close()
        self.proc.stderr.close()
