"""``ammr bridge``: run the robot-side bridge on a CAN bus (python-can) in real time.

Examples::

    ammr bridge --interface socketcan --channel can0                    # on the robot
    ammr bridge --interface remote --channel ws://127.0.0.1:54701/      # against `ammr plant --serve`
    ammr bridge --interface slcan --channel /dev/serial/by-id/usb-*CANable* --bus-option sleep_after_open=0
    ammr bridge -i socketcan -c can0 --mavlink udpin:0.0.0.0:14550 --mavlink-key ~/.ammr/mavlink.key

Enabling: the bridge never enables the boards by itself. The operator arms the robot from the
ground station (MAVLink arm) or through the Python API; ``--enable`` enables once every board
has booted (bench bring-up), and ``--twist VX,VY,WZ`` (with ``--enable``) then holds a body
twist, refreshed so the twist timeout does not zero it (a jog for the bench; Ctrl-C stops it).

Runs until Ctrl-C or SIGTERM (or ``--duration``). Shutdown is the bridge's controlled stop: zero
twist and an arm hold, a zero WheelCommand on the bus, ModeRequest disable, then the bus closes;
exit 0 -- or 3 (:data:`EXIT_LOG_FAILED`) when ``--record`` was given and the log stopped early (a
full disk: the bridge went on controlling the robot, told the ground station with a STATUSTEXT
and the SYS_STATUS logging bit, and raised a ``recording_failed`` event). A live status line on stderr (node states and heartbeat ages, odometry pose, frames/s,
E2E rejects, bus state and errors, safety flags, the ground link) is refreshed twice a second on
a terminal, every 5 s otherwise. Bad options or configuration: one ``error: ...`` line, exit 1.
"""

from __future__ import annotations

import argparse
import math
import sys

from ammr.tools._args import nonneg_float as _nonneg_float
from ammr.tools._args import StopOnSignals
from ammr.tools._args import add_reader_option, add_rx_coalesce_option, inline_rx
from ammr.tools._args import positive_int as _positive_int
from ammr.tools.spec_cmd import add_spec_arguments

#: Exit status when the session ran but its --record log stopped early (e.g. the disk filled up).
EXIT_LOG_FAILED = 3


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "bridge", help="run the robot-side bridge on a CAN bus (python-can) until Ctrl-C",
        description="Run the bridge (commands to the boards at the spec's rates, odometry, safety, node health) in "
                    "real time on a python-can bus. Interface, channel and bitrate follow python-can's conventions: "
                    "the options here, else CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE, else python-can's config file.")
    bus = p.add_argument_group("bus (python-can)")
    bus.add_argument("-i", "--interface", metavar="NAME",
                     help="python-can interface: socketcan, slcan, remote, virtual, ... (default: python-can config)")
    bus.add_argument("-c", "--channel", metavar="CH", action="append",
                     help="channel of each host bus, in the spec's order: 'can0', or 'can0,can1' (or the option "
                          "repeated) when the spec has two buses; for slcan the serial port (a glob is resolved "
                          "on every (re)open)")
    bus.add_argument("-b", "--bitrate", metavar="BIT/S", type=_positive_int,
                     help="bitrate passed to the interface (default: python-can config, else the spec's)")
    bus.add_argument("--can-config", metavar="FILE", help="python-can config file to read instead of the default ones")
    bus.add_argument("--can-context", metavar="SECTION", help="section of the python-can config file (default: default)")
    bus.add_argument("--bus-option", metavar="KEY=VALUE", action="append", default=[],
                     help="extra keyword argument for the interface, e.g. sleep_after_open=0 or tty_baudrate=921600 "
                          "for slcan (repeatable)")

    add_spec_arguments(p)
    p.add_argument("--config", metavar="DIR",
                   help="folder with the spec files (robot.toml, behaviour.toml, *.dbc); --robot/--behaviour/--dbc "
                        "override")

    link = p.add_argument_group("ground station (MAVLink 2)")
    link.add_argument("--mavlink", metavar="ADDRESS",
                      help="ground-station link: udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE[:BAUD]")
    link.add_argument("--mavlink-key", metavar="FILE",
                      help="MAVLink 2 signing key file (32 raw bytes, 64 hex digits or a one-word ASCII passphrase "
                           "line; docs/ground_station.md): sign everything, reject unsigned commands")

    run = p.add_argument_group("run")
    run.add_argument("--enable", action="store_true",
                     help="enable the boards once they have all booted (default: never; arm from the ground station "
                          "or the API)")
    run.add_argument("--twist", metavar="VX,VY,WZ",
                     help="with --enable: hold this body twist (m/s, m/s, rad/s) -- a bench jog")
    run.add_argument("--enable-timeout", metavar="S", type=_nonneg_float, default=10.0,
                     help="how long --enable waits for the boards (default 10 s; then it is an error)")
    run.add_argument("--duration", metavar="S", type=_nonneg_float, help="stop after S seconds (default: until Ctrl-C)")
    run.add_argument("--record", metavar="FILE.mcap",
                     help="log the session: every CAN frame received and sent, and the decoded topics (ROS 2 "
                          "schemas; opens in Foxglove; `ammr log info/decode/replay/plot FILE`)")
    from ammr.tools.log_cmd import add_can_layout_option

    add_can_layout_option(run)
    run.add_argument("--status", choices=("auto", "tty", "lines", "off"), default="auto",
                     help="live status on stderr: auto (refreshed line on a terminal, else a line every 5 s), tty, "
                          "lines, off")
    run.add_argument("--status-interval", metavar="S", type=_nonneg_float,
                     help="seconds between status lines (default 0.5 on a terminal, 5 otherwise)")
    tune = p.add_argument_group("real-time tuning (see bench/bridge.py)")
    tune.add_argument("--switch-interval", metavar="S", type=_nonneg_float,
                      help="sys.setswitchinterval while running (default 0.0002; 0: leave CPython's)")
    tune.add_argument("--rt-priority", metavar="N", type=int,
                      help="put the loop thread in SCHED_FIFO with priority N (1..99; needs CAP_SYS_NICE)")
    add_reader_option(tune)
    add_rx_coalesce_option(tune)
    p.set_defaults(func=run_bridge)




# -- configuration ---------------------------------------------------------------------------------

def parse_bus_options(items: list[str]) -> dict:
    """``KEY=VALUE`` -> {key: value}; values become int, float or bool when they look like one."""
    from ammr.errors import ConfigError

    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ConfigError(f"--bus-option {item!r}: expected KEY=VALUE (e.g. sleep_after_open=0)",
                              field="bus_option", value=item)
        v: object = value.strip()
        low = str(v).lower()
        if low in ("true", "false"):
            v = low == "true"
        else:
            for kind in (int, float):
                try:
                    v = kind(str(v))
                    break
                except ValueError:
                    continue
        out[key] = v
    return out


def parse_twist(text: str) -> tuple[float, float, float]:
    from ammr.errors import InputError

    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise InputError(f"--twist {text!r}: expected VX,VY,WZ (m/s, m/s, rad/s)", field="twist", value=text)
    out = []
    for name, p in zip(("vx_m_s", "vy_m_s", "wz_rad_s"), parts):
        try:
            v = float(p)
        except ValueError:
            raise InputError(f"--twist {text!r}: {name} = {p!r} is not a number", field=name, value=p) from None
        out.append(v)
    return out[0], out[1], out[2]


def host_bus_configs(args: argparse.Namespace, spec) -> dict:
    """The host's buses -> resolved BusConfig, like ``ammr plant`` (python-can's precedence)."""
    from ammr.runtime.transports import resolve_host_buses
    from ammr.tools.plant_cmd import split_channels

    chans = split_channels(args.channel) or None
    return resolve_host_buses(spec, args.interface, chans, args.bitrate, config_file=args.can_config,
                              context=args.can_context, **parse_bus_options(args.bus_option))


# -- the live status ---------------------------------------------------------------------------------

_SHORT = {"BOOT": "BOOT", "PRE_OPERATIONAL": "PRE-OP", "OPERATIONAL": "OP", "FAULT": "FAULT"}


def _age(s: float) -> str:
    if not math.isfinite(s):
        return "-"
    return f"{s * 1000:.0f}ms" if s < 1.0 else f"{s:.1f}s"


def format_status(st, rates: tuple[float, float]) -> str:
    """One line: time | nodes (state, heartbeat age) | odometry | frames/s | E2E | buses | flags | link."""
    s = st.state
    parts = [f"{st.t_s:7.1f} s"]
    nodes = []
    for n in s.nodes.values():
        state = _SHORT.get(n.state.name, n.state.name) if n.state is not None else "?"
        if not n.alive and n.heartbeats:
            state = "LOST"
        nodes.append(f"{n.name} {state} {_age(n.heartbeat_age_s)}" + (f" [{'+'.join(n.fault_names)}]"
                                                                          if n.fault_names else ""))
    parts.append(" ".join(nodes))
    od = s.odometry
    if od is not None:
        p = od.pose
        parts.append(f"odom x {p.x_m:+.2f} y {p.y_m:+.2f} m yaw {math.degrees(p.yaw_rad):+.0f} deg")
    else:
        parts.append("odom -")
    parts.append(f"rx {rates[0]:.0f}/s tx {rates[1]:.0f}/s")
    rx = s.rx
    ours = rx.e2e_crc_errors + rx.e2e_seq_errors
    boards = sum(n.board_e2e_crc_errors + n.board_e2e_seq_errors for n in s.nodes.values())
    parts.append(f"e2e rejects {ours}/{boards}")
    buses = []
    for b in st.buses.values():
        errs = b.rx_errors + b.tx_errors + b.open_errors
        buses.append(f"{b.channel} {b.state}" + (f" ({errs} errors, {b.reopens} reconnects)" if errs or b.reopens
                                                 else ""))
    parts.append(", ".join(buses))
    flags = [f.name for f in type(s.flags) if f and f in s.flags]
    parts.append("flags " + ("+".join(flags) if flags else "none"))
    gl = st.ground_link
    if gl is not None:
        parts.append(f"gcs hb {gl.gcs_heartbeats} lost {gl.gcs_lost} cmds {gl.commands_accepted}")
    return " | ".join(parts)


# -- the command -------------------------------------------------------------------------------------

def run_bridge(args: argparse.Namespace) -> int:
    import logging

    from ammr.bridge.runtime import DEFAULT_SWITCH_INTERVAL_S, Bridge
    from ammr.errors import ConfigError, InputError
    from ammr.firmware_spec import load_spec
    from ammr.tools.plant_cmd import spec_files

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO if args.debug else logging.WARNING, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")
    twist = parse_twist(args.twist) if args.twist is not None else None
    if twist is not None and not args.enable:
        raise ConfigError("--twist needs --enable (a disabled robot does not move)", field="twist", value=args.twist)
    if args.mavlink_key and not args.mavlink:
        raise ConfigError("--mavlink-key only goes with --mavlink ADDRESS", field="mavlink_key", value=args.mavlink_key)
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise ConfigError(f"--rt-priority {args.rt_priority}: must be 1..99", field="rt_priority",
                          value=args.rt_priority)
    if args.mavlink:
        try:
            from ammr.bridge.mavlink_io import parse_link_address
        except ImportError as exc:  # pragma: no cover - the link ships with the bridge
            raise ConfigError(f"--mavlink: the ground-station link is not available in this installation ({exc})",
                              field="mavlink", value=args.mavlink) from None
        parse_link_address(args.mavlink)   # a bad address is an error before anything opens

    files = spec_files(args)
    spec = load_spec(files["dbc"], files["behaviour"], files["robot"])
    cfgs = host_bus_configs(args, spec)
    si = DEFAULT_SWITCH_INTERVAL_S if args.switch_interval is None else (args.switch_interval or None)
    bridge = Bridge(cfgs, spec=spec, switch_interval_s=si, rt_priority=args.rt_priority,
                    inline_rx=inline_rx(args), rx_coalesce_s=args.rx_coalesce)
    if twist is not None:
        # The core's own checks (finite, within [limits.base]) before anything runs.
        try:
            bridge.core.set_twist(*twist, t_s=0.0)
        except InputError as exc:
            raise InputError(f"--twist {args.twist}: {exc}", field=exc.field, value=exc.value) from None
        bridge.core.stop_base(t_s=0.0)
    if args.mavlink:
        bridge.add_ground_link(args.mavlink, key_file=args.mavlink_key)
    if args.record:
        try:
            bridge.record(args.record, can_layout=args.can_layout)
        except OSError as exc:
            raise ConfigError(f"--record {args.record}: cannot write: {exc.strerror or exc}", field="record",
                              value=args.record) from None

    report = None
    with StopOnSignals() as signals:
        try:
            bridge.start()
            for name, cfg in bridge.bus_configs.items():
                print(f"ammr bridge: bus {name} on {cfg.describe()}", flush=True)
            if args.mavlink:
                tr = bridge.ground_transport
                where = tr.local_address if hasattr(tr, "local_address") else tr.description
                print(f"ammr bridge: ground link {args.mavlink} ({where})", flush=True)
            print("ammr bridge: running" + (f" for {args.duration:g} s" if args.duration is not None
                                            else "; Ctrl-C or SIGTERM stops")
                  + ("; enabling when the boards are up" if args.enable else "; not enabled (arm from the ground station "
                     "or the API, or --enable)"), flush=True)
            if bridge.status().rt_priority.startswith("not set"):
                print(f"ammr bridge: real-time priority {bridge.status().rt_priority}", file=sys.stderr, flush=True)
            _loop(args, bridge, twist, signals)
        finally:
            report = bridge.stop()
    if bridge.runner.error is not None:
        raise bridge.runner.error
    st = bridge.status()
    how = ("zero WheelCommand sent" if report.base_was_active else "base not active") \
        if report.zero_wheel_command_sent else f"NO zero WheelCommand ({report.detail})"
    print(f"ammr bridge: stopped after {st.t_s:.1f} s ({how}, disable {'sent' if report.disable_sent else 'NOT sent'}): "
          f"rx {st.rx_frames} tx {st.tx_frames} frames, bus errors {st.bus_errors}, reconnects {st.reconnects}",
          file=sys.stderr, flush=True)
    rec = bridge.recorder
    if rec is not None:
        if rec.error is not None:
            print(f"ammr bridge: the log {args.record} stopped early: {rec.error} (what it holds: `ammr log repair "
                  f"{args.record}`); exit {EXIT_LOG_FAILED}", file=sys.stderr, flush=True)
            return EXIT_LOG_FAILED
        print(f"ammr bridge: log {args.record} ({sum(rec.counts.values())} messages, {rec.can_frames} raw CAN frames"
              f"{', batched' if rec.can_layout == 'batch' else ''})", file=sys.stderr, flush=True)
    return 0


def _loop(args, bridge, twist, signals) -> None:
    """Until a signal, --duration or the runner stopping: --enable/--twist and the status line."""
    import time

    from ammr.errors import AmmrError, TransportError
    from ammr.protocol.messages import NodeState

    err = sys.stderr
    mode = args.status
    if mode == "auto":
        mode = "tty" if err.isatty() else "lines"
    interval = args.status_interval or (0.5 if mode == "tty" else 5.0)
    t_start = time.monotonic()
    t_end = None if args.duration is None else t_start + args.duration
    next_status = t_start + (interval if mode == "tty" else min(interval, 1.0))
    last_t = t_start
    st0 = bridge.runner.stats
    last_rx, last_tx = st0.rx_frames, st0.tx_frames
    width = 0
    want_enable = args.enable
    enabled_at = None
    next_twist = 0.0
    while not signals.stop and bridge.running:
        now = time.monotonic()
        if t_end is not None and now >= t_end:
            break
        if want_enable:
            nodes = bridge.state().nodes.values()
            if nodes and all(n.alive and n.state in (NodeState.PRE_OPERATIONAL, NodeState.OPERATIONAL) for n in nodes):
                bridge.enable()
                want_enable = False
                enabled_at = now
                print(f"ammr bridge: enabled at {bridge.t_s:.2f} s", file=err, flush=True)
            elif now - t_start > args.enable_timeout:
                missing = ", ".join(n.name for n in nodes if not n.alive) or "none"
                raise TransportError(f"--enable: the boards did not all come up within {args.enable_timeout:g} s "
                                     f"(no heartbeat from: {missing})", field="enable", value=args.enable_timeout)
        if twist is not None and enabled_at is not None and now >= next_twist:
            try:
                bridge.set_twist(*twist)
            except AmmrError as exc:   # e.g. the e-stop got latched: report, keep running
                print(f"ammr bridge: twist refused: {exc}", file=err, flush=True)
                twist = None
            next_twist = now + 0.1
        if mode != "off" and now >= next_status:
            try:
                st = bridge.status()
            except AmmrError:
                st = None
            if st is not None:
                dt = max(now - last_t, 1e-6)
                rates = ((st.rx_frames - last_rx) / dt, (st.tx_frames - last_tx) / dt)
                last_t, last_rx, last_tx = now, st.rx_frames, st.tx_frames
                line = format_status(st, rates)
                if mode == "tty":
                    err.write("\r" + line + " " * max(0, width - len(line)))
                    width = len(line)
                else:
                    err.write(line + "\n")
                err.flush()
            next_status = now + interval
        time.sleep(0.02)
    if width:
        err.write("\n")
        err.flush()
