"""``ammr bridge``: against ``ammr plant --serve`` in another process over python-can-remote on
127.0.0.1 (the bridge in a third process, a python-can client here watching the bus), in-process
runs on ``virtual``, Ctrl-C, and bad flags as one-line errors.

Bounded everywhere: every wait has a deadline, every subprocess is killed at teardown if it is
still alive, and the ``no_leaks`` fixture fails a test that leaves a virtual channel or a thread.
"""

from __future__ import annotations

import os
import re
import signal
import threading
import time

import can
import pytest

from ammr.firmware_spec import default_spec
from ammr.plant_models.plant import RobotPlant
from ammr.runtime.canbus import BusConfig, bus_factory, close_bus
from ammr.runtime.realtime import RealtimeRunner
from ammr.protocol.codec import Codec
from ammr.protocol.messages import ModeRequest, RequestedMode, WheelCommand
from ammr.tools.cli import main

pytestmark = [pytest.mark.realtime, pytest.mark.usefixtures("no_leaks", "no_can_environment")]

URL_RE = re.compile(r"served on (ws://127\.0\.0\.1:\d+/)")
SPEC = default_spec()
_counter = iter(range(1, 1_000_000))


class Watcher:
    """A python-can client recording WheelCommand and ModeRequest frames (decoded by value)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.codec = Codec(SPEC)
        self.ids = {SPEC.frame("WheelCommand").frame_id, SPEC.frame("ModeRequest").frame_id}
        self.seen: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None or msg.arbitration_id not in self.ids:
                continue
            self.codec.reset_e2e()      # a listener judges values, not sequences
            self.seen.append((time.monotonic(), self.codec.decode(msg.arbitration_id, bytes(msg.data))))

    def wheels(self) -> list[WheelCommand]:
        return [m for _, m in list(self.seen) if isinstance(m, WheelCommand)]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        close_bus(self.bus)


def _moving(w: WheelCommand) -> bool:
    return max(abs(w.speed_fl_rad_s), abs(w.speed_fr_rad_s), abs(w.speed_rr_rad_s), abs(w.speed_rl_rad_s)) > 0.5


def _zero(w: WheelCommand) -> bool:
    return (w.speed_fl_rad_s, w.speed_fr_rad_s, w.speed_rr_rad_s, w.speed_rl_rad_s) == (0.0, 0.0, 0.0, 0.0)


def test_bridge_process_drives_a_plant_process_and_stops_cleanly_on_sigterm(ammr_process):
    """Three processes' worth of python-can-remote on 127.0.0.1: the plant serves the bus, the
    bridge enables it and holds a twist (--enable --twist), a client here watches. SIGTERM: the
    bridge exits 0, and the last WheelCommand on the bus is zero, followed by ModeRequest disable."""
    plant = ammr_process("plant", "--serve", "127.0.0.1:0", "--status", "off", "--seed", "5")
    url = plant.wait_for_line(URL_RE, 30.0).group(1)
    watcher = Watcher(can.Bus(interface="remote", channel=url))
    try:
        bridge = ammr_process("bridge", "--interface", "remote", "--channel", url, "--enable", "--twist", "0.4,0,0",
                              "--status", "lines", "--status-interval", "0.3")
        bridge.wait_for_line(re.compile(r"bus can0 on remote:ws://127\.0\.0\.1"), 30.0)
        bridge.wait_for_line(re.compile(r"enabled at"), 15.0)
        deadline = time.monotonic() + 10.0
        while not any(_moving(w) for w in watcher.wheels()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any(_moving(w) for w in watcher.wheels()), bridge.output()
        bridge.wait_for_line(re.compile(r"wheel OP .*odom x \+0\.\d\d"), 10.0)
        t_term = time.monotonic()
        bridge.proc.send_signal(signal.SIGTERM)
        rc = bridge.proc.wait(15)
        elapsed = time.monotonic() - t_term
        time.sleep(0.3)                          # frames still in flight through the server
        bridge.close()
    finally:
        watcher.close()
    err = "".join(bridge.stderr)
    assert rc == 0, bridge.output()
    assert elapsed < 8.0, elapsed
    assert "Traceback" not in err
    assert re.search(r"stopped after [\d.]+ s \(zero WheelCommand sent, disable sent\)", err), err
    status = [ln for ln in bridge.stderr if " | " in ln]
    assert any(re.search(r"wheel OP \d+ms arm OP \d+ms sensor OP \d+ms \| odom x [+-]\d\.\d\d y .* \| "
                         r"rx \d+/s tx \d+/s \| e2e rejects \d+/\d+ \| can0 open \| flags ", ln) for ln in status), status
    seen = list(watcher.seen)
    wheels = [(t, m) for t, m in seen if isinstance(m, WheelCommand)]
    assert wheels and _zero(wheels[-1][1]), wheels[-5:]
    last_moving = max(t for t, m in wheels if _moving(m))
    disables = [t for t, m in seen if isinstance(m, ModeRequest) and m.requested_mode == RequestedMode.DISABLE]
    assert disables and disables[-1] >= last_moving
    plant.proc.send_signal(signal.SIGTERM)
    assert plant.proc.wait(15) == 0


# -- in-process ------------------------------------------------------------------------------------

def _plant_runner(ch: str) -> RealtimeRunner:
    plant = RobotPlant(SPEC, seed=2)
    return RealtimeRunner(plant.nodes, {"can0": bus_factory(BusConfig("virtual", ch))}, advance=plant.advance,
                          name="plant")


def test_bridge_runs_for_a_duration_on_virtual_and_enables(capsys):
    ch = f"ammr-cli-bridge-{next(_counter)}"
    with _plant_runner(ch):
        rc = main(["bridge", "--interface", "virtual", "--channel", ch, "--enable", "--duration", "1.5",
                   "--status", "lines", "--status-interval", "0.4"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert f"bus can0 on virtual:{ch} @ 1000 kbit/s" in out
    assert "enabled at" in err and "stopped after" in err and "disable sent" in err
    assert any(" | " in ln and "wheel " in ln for ln in err.splitlines()), err


def test_bridge_without_enable_never_enables(capsys):
    ch = f"ammr-cli-bridge-{next(_counter)}"
    with _plant_runner(ch):
        rc = main(["bridge", "--interface", "virtual", "--channel", ch, "--duration", "0.8", "--status", "lines",
                   "--status-interval", "0.3"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "not enabled" in out and "enabled at" not in err
    assert "base not active" in err
    assert any("flags DISABLED" in ln for ln in err.splitlines() if " | " in ln), err


def test_ctrl_c_stops_the_bridge_cleanly_with_exit_0(capsys):
    before = signal.getsignal(signal.SIGINT)   # (SIG_IGN where the suite runs as a background job)
    ch = f"ammr-cli-bridge-{next(_counter)}"
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT))
    with _plant_runner(ch):
        timer.start()
        try:
            t0 = time.monotonic()
            rc = main(["bridge", "--interface", "virtual", "--channel", ch, "--status", "off", "--duration", "20"])
            elapsed = time.monotonic() - t0
        finally:
            timer.cancel()
            timer.join()
    out, err = capsys.readouterr()
    assert rc == 0 and elapsed < 8.0, err
    assert "stopped after" in err and "Traceback" not in err
    assert signal.getsignal(signal.SIGINT) is before   # handlers restored


@pytest.mark.parametrize("argv, message", [
    (["--interface", "nope", "--channel", "x"], r"^error: unknown CAN interface 'nope'; available: .*virtual"),
    (["--channel", "x"], r"^error: no CAN interface given"),
    (["--interface", "virtual", "--channel", "a,b"], r"^error: the host is on 1 bus \(can0\) but 2 channel"),
    (["--interface", "virtual", "--config", "/nonexistent/dir"], r"^error: --config /nonexistent/dir: not a folder"),
    (["--interface", "remote", "--channel", "ws://127.0.0.1:1/"], r"^error: cannot open CAN bus remote:ws://127.0.0.1:1/"),
    (["--interface", "virtual", "--channel", "x", "--twist", "0.1,0,0"], r"^error: --twist needs --enable"),
    (["--interface", "virtual", "--channel", "x", "--enable", "--twist", "0.1,0"], r"^error: --twist '0.1,0': expected"),
    (["--interface", "virtual", "--channel", "x", "--enable", "--twist", "nan,0,0"],
     r"^error: --twist nan,0,0: twist vx_m_s = nan: must be a finite number"),
    (["--interface", "virtual", "--channel", "x", "--enable", "--twist", "0,9,0"],
     r"^error: --twist 0,9,0: twist vy_m_s = 9.0 \(base_link\) is beyond its limit \+-1.5"),
    (["--interface", "virtual", "--channel", "x", "--mavlink", "udpin:nowhere"], r"^error: MAVLink address 'udpin:nowhere'"),
    (["--interface", "virtual", "--channel", "x", "--mavlink-key", "k"], r"^error: --mavlink-key only goes with"),
    (["--interface", "virtual", "--channel", "x", "--bus-option", "novalue"], r"^error: --bus-option 'novalue'"),
    (["--interface", "slcan", "--channel", "/nonexistent/ttyACM9"], r"^error: cannot open CAN bus slcan:/nonexistent"),
    (["--interface", "virtual", "--channel", "x", "--rt-priority", "0"], r"^error: --rt-priority 0: must be 1..99"),
])
def test_bad_flags_are_one_line_errors(argv, message, capsys):
    rc = main(["bridge", *argv, "--duration", "0.1", "--status", "off"])
    err = capsys.readouterr().err
    assert rc == 1
    assert re.search(message, err), err
    assert "Traceback" not in err and len([ln for ln in err.splitlines() if ln.startswith("error:")]) == 1


def test_argparse_rejects_a_negative_duration(capsys):
    with pytest.raises(SystemExit) as info:
        main(["bridge", "--interface", "virtual", "--duration", "-1"])
    assert info.value.code == 2 and "error:" in capsys.readouterr().err


def test_enable_times_out_with_an_error_when_no_board_answers(capsys):
    rc = main(["bridge", "--interface", "virtual", "--channel", f"ammr-cli-empty-{next(_counter)}", "--enable",
               "--enable-timeout", "0.5", "--status", "off"])
    err = capsys.readouterr().err
    assert rc == 1 and "error: --enable: the boards did not all come up within 0.5 s" in err, err
