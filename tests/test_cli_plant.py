"""``ammr plant``: in-process runs on ``virtual``, bad flags, and the two-process setup through
python-can-remote on 127.0.0.1 (the plant as a subprocess, a plain python-can client here).

Bounded everywhere: every wait has a deadline, every subprocess is killed at teardown if it is
still alive, and the ``no_leaks`` fixture fails a test that leaves a virtual channel or a thread.
"""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from pathlib import Path

import can
import pytest

from ammr.errors import ProtocolError
from ammr.firmware_spec import default_spec, resource_path
from ammr.protocol.codec import Codec
from ammr.protocol.messages import (
    Heartbeat,
    ModeRequest,
    NodeState,
    RequestedMode,
    TargetNode,
    WheelCommand,
    WheelEncoders,
)
from ammr.runtime.canbus import close_bus
from ammr.tools.cli import main

pytestmark = [pytest.mark.realtime, pytest.mark.usefixtures("no_leaks", "no_can_environment")]

URL_RE = re.compile(r"served on (ws://127\.0\.0\.1:\d+/)")






# -- in-process ------------------------------------------------------------------------------------

def test_plant_runs_for_a_duration_on_virtual(capsys):
    t0 = time.monotonic()
    rc = main(["plant", "--interface", "virtual", "--channel", "ammr-cli-1", "--duration", "0.3", "--status", "lines",
               "--seed", "4"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert time.monotonic() - t0 < 5.0
    assert "bus can0 on virtual:ammr-cli-1 @ 1000 kbit/s" in out
    assert "stopped after" in err and "bus errors 0" in err


def test_plant_from_a_config_folder_and_environment(tmp_path, monkeypatch, capsys):
    for name in ("behaviour.toml", "robot.toml"):
        (tmp_path / name).write_text(resource_path(name).read_text(encoding="utf-8"))
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "ammr-cli-env")
    rc = main(["plant", "--config", str(tmp_path), "--duration", "0.1", "--status", "off"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "bus can0 on virtual:ammr-cli-env" in out


def test_plant_status_line_shows_states_rates_and_faults(capsys):
    pytest.importorskip("ammr.plant_models.faults")
    rc = main(["plant", "--interface", "virtual", "--channel", "ammr-cli-2", "--duration", "1.1", "--status", "lines",
               "--fault", "silence:arm@0.2+0.3"])
    err = capsys.readouterr().err
    assert rc == 0, err
    status = [ln for ln in err.splitlines() if " | " in ln]
    assert status, err
    assert re.search(r"wheel (BOOT|PRE-OP|OP|FAULT) arm \S+ sensor \S+ \| rx \d+/s tx \d+/s \| faults \S+.* \| "
                     r"e2e rejects \d+ \| can0 open", status[0]), status[0]
    assert "fault start: silence:arm" in err and "fault end: silence:arm" in err


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML literal for {v!r} here")


def _two_bus_behaviour(tmp_path: Path) -> Path:
    """The shipped behaviour.toml with its bus tables replaced by two buses: can0 for the host
    and every board but the arm, can1 for the host and the arm (same settings as the shipped
    bus). Built from the parsed file, not a text pattern, so a reformatted file still gives the
    two-bus spec; a file without one bus to split fails here (it is the test's premise)."""
    import re
    import tomllib

    text = resource_path("behaviour.toml").read_text(encoding="utf-8")
    buses = tomllib.loads(text).get("buses", {})
    assert len(buses) == 1, f"the shipped behaviour.toml has buses {sorted(buses)}; this test splits one bus in two"
    (name, bus), = buses.items()
    assert "arm" in bus["nodes"] and "host" in bus["nodes"], bus
    settings = {k: v for k, v in bus.items() if k != "nodes"}
    tables = []
    for bus_name, nodes in (("can0", [n for n in bus["nodes"] if n != "arm"]), ("can1", ["host", "arm"])):
        lines = [f"[buses.{bus_name}]"] + [f"{k} = {_toml_value(v)}" for k, v in settings.items()]
        tables.append("\n".join(lines + [f"nodes = {_toml_value(nodes)}"]) + "\n")
    # Cut every [buses.*] table (header to the next table header) and put the two in its place.
    spans = [(m.start(), m.end()) for m in re.finditer(r"(?ms)^\[buses\.[^\]]+\]\s*$.*?(?=^\[|\Z)", text)]
    assert len(spans) == 1, spans
    (a, b), = spans
    two = text[:a] + "\n".join(tables) + "\n" + text[b:]
    got = tomllib.loads(two)["buses"]
    assert {k: v["nodes"] for k, v in got.items()} == {"can0": [n for n in bus["nodes"] if n != "arm"],
                                                        "can1": ["host", "arm"]}
    p = tmp_path / "behaviour.toml"
    p.write_text(two, encoding="utf-8")
    return p


def test_two_bus_spec_maps_channels_in_order(tmp_path, capsys):
    beh = _two_bus_behaviour(tmp_path)
    rc = main(["plant", "--behaviour", str(beh), "--interface", "virtual", "--channel", "ammr-a,ammr-b",
               "--duration", "0.1", "--status", "off"])
    out, err = capsys.readouterr()
    assert rc == 0, f"the two-bus spec must load and run: {err.strip()}"
    assert "bus can0 on virtual:ammr-a" in out and "bus can1 on virtual:ammr-b" in out
    rc = main(["plant", "--behaviour", str(beh), "--interface", "virtual", "--channel", "ammr-a", "--duration", "0.1"])
    assert rc == 1
    assert "error: the spec has 2 buses (can0, can1) but --channel gave 1" in capsys.readouterr().err
    rc = main(["plant", "--behaviour", str(beh), "--interface", "virtual", "--channel", "x", "--channel", "x",
               "--duration", "0.1"])
    assert rc == 1 and "both mapped to virtual:x" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--interface", "nope", "--channel", "x"], r"error: unknown CAN interface 'nope'; available: .*virtual"),
    (["--interface", "virtual", "--channel", "a,b"], r"error: the spec has 1 bus \(can0\) but --channel gave 2"),
    (["--serve", "0.0.0.0:0"], r"error: --serve 0.0.0.0:0: 0.0.0.0 is not a loopback address.*--serve-public"),
    (["--serve", "127.0.0.1:notaport"], r"error: --serve 127.0.0.1:notaport: port 'notaport' is not a number"),
    (["--serve", "127.0.0.1:0", "--interface", "virtual"], r"error: --serve runs the plant on its own virtual bus"),
    (["--serve-public", "--interface", "virtual"], r"error: --serve-public only goes with --serve"),
    (["--interface", "virtual", "--config", "/nonexistent/dir"], r"error: --config /nonexistent/dir: not a folder"),
    (["--interface", "remote", "--channel", "ws://127.0.0.1:1/"], r"error: cannot open CAN bus remote:ws://127.0.0.1:1/"),
    (["--channel", "x"], r"error: no CAN interface given"),
])
def test_bad_flags_are_one_line_errors(argv, message, capsys):
    rc = main(["plant", *argv, "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 1
    assert re.search(message, err), err
    assert "Traceback" not in err


def test_bad_fault_is_an_error_naming_it(capsys):
    pytest.importorskip("ammr.plant_models.faults")
    rc = main(["plant", "--interface", "virtual", "--channel", "x", "--fault", "drop:NoSuchFrame@1", "--duration", "0.1"])
    assert rc == 1 and "NoSuchFrame" in capsys.readouterr().err


def test_bad_wheel_fmu_is_an_error(tmp_path, capsys):
    pytest.importorskip("ammr.plant_models.fmu")
    rc = main(["plant", "--interface", "virtual", "--channel", "x", "--wheel-fmu", str(tmp_path / "missing.fmu"),
               "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 1 and "missing.fmu" in err and "Traceback" not in err


def test_field_file_is_read_and_a_bad_one_is_an_error(tmp_path, capsys):
    pytest.importorskip("ammr.plant_models.physics.radiation")
    rc = main(["plant", "--interface", "virtual", "--channel", "x", "--field", str(tmp_path / "nofield.toml"),
               "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 1 and "nofield.toml" in err and "Traceback" not in err


def test_argparse_rejects_a_negative_duration(capsys):
    with pytest.raises(SystemExit) as info:
        main(["plant", "--interface", "virtual", "--duration", "-1"])
    assert info.value.code == 2 and "error:" in capsys.readouterr().err


# -- two processes through python-can-remote on 127.0.0.1 ----------------------------------------

def drive_plant_from_a_client(client: can.BusABC) -> None:
    """A plain python-can client: waits for the wheel board to boot, enables the boards, sends
    WheelCommands at 100 Hz with host heartbeats (encoded by ammr.protocol.Codec) and checks the
    feedback: WheelEncoders counting up at about the spec rate, wheel heartbeat OPERATIONAL.
    (Also run on socketcan/vcan0 by test_socketcan.py.)"""
    spec = default_spec()
    codec = Codec(spec)
    hb_wheel = spec.frame("Heartbeat_Wheel").frame_id
    enc_id = spec.frame("WheelEncoders").frame_id
    encoders: list[tuple[float, WheelEncoders]] = []
    wheel_states: list[NodeState] = []
    undecodable = 0

    def send(msg) -> None:
        arb, data = codec.encode(msg)
        client.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def pump(until: float, wheels: bool) -> None:
        nonlocal undecodable
        next_cmd = next_hb = time.monotonic()
        while (now := time.monotonic()) < until:
            if now >= next_hb:
                send(Heartbeat(0, NodeState.OPERATIONAL, 0.0, 0, 0))
                next_hb += 0.1
            if wheels and now >= next_cmd:
                send(WheelCommand(3.0, 3.0, 3.0, 3.0))
                next_cmd += 0.01
            msg = client.recv(max(0.0, min(next_cmd if wheels else next_hb, next_hb) - time.monotonic()))
            if msg is None or msg.arbitration_id not in (hb_wheel, enc_id):
                continue
            try:
                m = codec.decode(msg.arbitration_id, bytes(msg.data))
            except ProtocolError:
                undecodable += 1
                continue
            if isinstance(m, Heartbeat):
                wheel_states.append(m.node_state)
            else:
                encoders.append((time.monotonic(), m))

    # Boot: the wheel board reports PRE_OPERATIONAL once it has booted.
    deadline = time.monotonic() + 5.0
    while NodeState.PRE_OPERATIONAL not in wheel_states and time.monotonic() < deadline:
        pump(time.monotonic() + 0.1, wheels=False)
    assert NodeState.PRE_OPERATIONAL in wheel_states, wheel_states
    send(ModeRequest(TargetNode.ALL, RequestedMode.ENABLE))
    encoders.clear()
    t_start = time.monotonic()
    pump(t_start + 1.2, wheels=True)
    assert undecodable == 0
    assert wheel_states[-1] == NodeState.OPERATIONAL, wheel_states[-5:]
    late = [m for t, m in encoders if t > t_start + 0.4]
    assert len(late) >= 0.5 * 80, len(late)           # ~100 Hz for 0.8 s, wide margin for a loaded CI box
    counts = [m.count_fl for m in late]
    assert (counts[-1] - counts[0]) % 65536 > 100       # the wheels turn: the encoders count up


def stop_with_sigterm(plant) -> None:
    """SIGTERM: exit 0 within 5 s, a closing line, no traceback, a live status line was printed."""
    t0 = time.monotonic()
    plant.proc.send_signal(signal.SIGTERM)
    rc = plant.proc.wait(10)
    assert rc == 0, "".join(plant.stderr)
    assert time.monotonic() - t0 < 5.0
    plant.close()
    err = "".join(plant.stderr)
    assert "stopped after" in err and "Traceback" not in err
    assert any(" | " in ln and "wheel " in ln for ln in plant.stderr), err


def test_plant_process_over_python_can_remote(plant_process):
    """The plant in its own process serving python-can-remote; a plain python-can client here
    enables the boards, commands the wheels and receives feedback; SIGTERM ends it with 0."""
    plant = plant_process("--serve", "127.0.0.1:0", "--status", "lines", "--seed", "2")
    url = plant.wait_for_line(URL_RE, 20.0).group(1)
    client = can.Bus(interface="remote", channel=url)
    try:
        drive_plant_from_a_client(client)
    finally:
        close_bus(client)
    stop_with_sigterm(plant)


def test_ctrl_c_stops_the_plant_cleanly_with_exit_0(capsys):
    """SIGINT (Ctrl-C) in the process running ``ammr plant``: a clean stop, exit 0, no traceback."""
    before = signal.getsignal(signal.SIGINT)   # (SIG_IGN where the suite runs as a background job)
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        t0 = time.monotonic()
        rc = main(["plant", "--serve", "127.0.0.1:0", "--status", "off", "--duration", "20"])
        elapsed = time.monotonic() - t0
    finally:
        timer.cancel()
        timer.join()
    out, err = capsys.readouterr()
    assert rc == 0 and elapsed < 5.0, err
    assert URL_RE.search(out) and "stopped after" in err and "Traceback" not in err
    assert signal.getsignal(signal.SIGINT) is before   # handlers restored


def test_plant_process_bad_flag_exits_non_zero(plant_process):
    plant = plant_process("--interface", "nope", "--channel", "x")
    assert plant.proc.wait(20) == 1
    plant.close()
    assert "".join(plant.stderr).startswith("error: unknown CAN interface 'nope'")
