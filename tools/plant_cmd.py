"""``ammr plant``: run the emulated robot (every board) on a python-can bus in real time.

Examples::

    ammr plant --interface socketcan --channel vcan0
    ammr plant --serve 127.0.0.1:54701            # python-can-remote server; others join with
                                                 # interface=remote, channel=ws://127.0.0.1:54701/
    ammr plant --interface virtual --channel can0,can1 --config my_robot/ --seed 3 --duration 10

Runs until Ctrl-C or SIGTERM (or ``--duration``) and exits 0 after a clean shutdown. A live
status line on stderr (node states, frames/s, faults, E2E rejects, bus state) is refreshed twice
a second on a terminal, every few seconds otherwise. The bus lines (and the URL with
``--serve``) are printed on stdout at start.
"""

from __future__ import annotations

import argparse
import sys

from ammr.tools._args import nonneg_float as _nonneg_float
from ammr.tools._args import StopOnSignals
from ammr.tools._args import add_reader_option, add_rx_coalesce_option, inline_rx
from ammr.tools._args import positive_int as _positive_int
from ammr.tools.spec_cmd import add_spec_arguments

DEFAULT_SERVE_HOST = "127.0.0.1"


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "plant", help="run the emulated robot on a CAN bus (python-can) until Ctrl-C",
        description="Run the emulated robot (wheel, arm and sensor boards, motors, arm, sensors) in real time "
                    "on a python-can bus. Interface, channel and bitrate follow python-can's conventions: "
                    "the options here, else CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE, else python-can's config "
                    "file.")
    bus = p.add_argument_group("bus (python-can)")
    bus.add_argument("-i", "--interface", metavar="NAME",
                     help="python-can interface: socketcan, virtual, remote, slcan, ... (default: python-can config)")
    bus.add_argument("-c", "--channel", metavar="CH", action="append",
                     help="channel of each spec bus, in the spec's order: 'vcan0', or 'can0,can1' (or the option "
                          "repeated) when the spec has two buses")
    bus.add_argument("-b", "--bitrate", metavar="BIT/S", type=_positive_int,
                     help="bitrate passed to the interface (default: python-can config, else the spec's)")
    bus.add_argument("--can-config", metavar="FILE", help="python-can config file to read instead of the default ones")
    bus.add_argument("--can-context", metavar="SECTION", help="section of the python-can config file (default: default)")
    bus.add_argument("--serve", metavar="HOST:PORT",
                     help="start a python-can-remote server on a virtual bus at HOST:PORT (port 0: any free port; "
                          "one port per spec bus) and run the plant on it; other processes join with "
                          "interface=remote, channel=ws://HOST:PORT/")
    bus.add_argument("--serve-public", action="store_true",
                     help="allow --serve on a non-loopback address (the remote protocol has no authentication)")

    add_spec_arguments(p)
    model = p.add_argument_group("plant")
    model.add_argument("--config", metavar="DIR",
                       help="folder with the robot, behaviour and radiation-field files (robot.toml, behaviour.toml, "
                            "*.dbc, radiation_field.toml or field.toml); --robot/--behaviour/--dbc/--field override")
    model.add_argument("--field", metavar="FILE", help="radiation field TOML (default: the shipped field)")
    model.add_argument("--seed", metavar="N", type=int, default=0, help="seed of the plant's noise (default 0)")
    model.add_argument("--wheel-fmu", metavar="PATH", help="FMI 2.0 co-simulation FMU for the wheel drives")
    model.add_argument("--fault", metavar="SPEC", action="append", default=[],
                       help="inject a fault, e.g. drop:WheelCommand@5+0.5 or silence:arm@10+2 (repeatable)")
    model.add_argument("--control", metavar="HOST:PORT",
                       help="serve a control channel (ground truth, fault injection) on this loopback address "
                            "(port 0: any free port; the address is printed), for HIL suites in another process")
    model.add_argument("--scenario", metavar="FILE|NAME", help="fault scenario TOML (or a shipped scenario's name)")

    run = p.add_argument_group("run")
    run.add_argument("--duration", metavar="S", type=_nonneg_float, help="stop after S seconds (default: until Ctrl-C)")
    run.add_argument("--status", choices=("auto", "tty", "lines", "off"), default="auto",
                     help="live status on stderr: auto (refreshed line on a terminal, else a line every 5 s), tty, "
                          "lines, off")
    add_reader_option(run)
    add_rx_coalesce_option(run)
    p.set_defaults(func=run_plant)




# -- configuration ---------------------------------------------------------------------------------

def parse_serve(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[::1]:PORT``, ``:PORT`` or ``PORT`` (host default 127.0.0.1)."""
    from ammr.errors import ConfigError

    t = text.strip()
    host, port_s = DEFAULT_SERVE_HOST, t
    if t.startswith("["):
        end = t.find("]")
        if end < 0 or not t[end + 1:].startswith(":"):
            raise ConfigError(f"--serve {text}: expected [IPv6]:PORT", field="serve", value=text)
        host, port_s = t[1:end], t[end + 2:]
    elif ":" in t:
        host, _, port_s = t.rpartition(":")
        host = host or DEFAULT_SERVE_HOST
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"--serve {text}: port {port_s!r} is not a number (expected HOST:PORT)", field="serve",
                          value=text) from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"--serve {text}: port {port} is outside 0..65535", field="serve", value=text)
    return host, port


def spec_files(args: argparse.Namespace) -> dict[str, str | None]:
    """dbc/behaviour/robot/field paths from --config DIR, overridden by the single-file options."""
    from pathlib import Path

    from ammr.errors import ConfigError

    files: dict[str, str | None] = {"dbc": None, "behaviour": None, "robot": None, "field": None}
    if args.config:
        d = Path(args.config)
        if not d.is_dir():
            raise ConfigError(f"--config {args.config}: not a folder (it takes the folder with robot.toml, "
                              "behaviour.toml, *.dbc, radiation_field.toml)", field="config", value=args.config)
        dbcs = sorted(d.glob("*.dbc"))
        if len(dbcs) > 1:
            preferred = d / "ammr.dbc"
            if preferred not in dbcs:
                raise ConfigError(f"--config {d}: several DBC files ({', '.join(p.name for p in dbcs)}); name one "
                                  "ammr.dbc or pick it with --dbc", field="config", value=str(d))
            dbcs = [preferred]
        if dbcs:
            files["dbc"] = str(dbcs[0])
        for key, names in (("behaviour", ("behaviour.toml",)), ("robot", ("robot.toml",)),
                           ("field", ("radiation_field.toml", "field.toml"))):
            for name in names:
                if (d / name).is_file():
                    files[key] = str(d / name)
                    break
        if not any(files.values()):
            raise ConfigError(f"--config {d}: no robot.toml, behaviour.toml, *.dbc or radiation_field.toml in it",
                              field="config", value=str(d))
    for key in ("dbc", "behaviour", "robot", "field"):
        if getattr(args, key, None):
            files[key] = getattr(args, key)
    return files


def split_channels(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for item in values or []:
        parts = [c.strip() for c in item.split(",")]
        if any(not c for c in parts):
            from ammr.errors import ConfigError

            raise ConfigError(f"--channel {item!r}: empty channel name", field="channel", value=item)
        out += parts
    return out


def bus_configs(args: argparse.Namespace, spec) -> dict:
    """Spec bus name -> resolved :class:`~ammr.runtime.canbus.BusConfig` (no --serve)."""
    from ammr.errors import ConfigError
    from ammr.runtime.canbus import resolve_bus_config

    names = list(spec.buses)
    chans = split_channels(args.channel)
    listing = f"{len(names)} bus{'es' if len(names) != 1 else ''} ({', '.join(names)})"
    if chans and len(chans) != len(names):
        raise ConfigError(f"the spec has {listing} but --channel gave {len(chans)} ({', '.join(chans)}): give one "
                          "channel per spec bus, in that order (e.g. --channel can0,can1)", field="channel",
                          value=chans)
    opts = {"config_file": args.can_config, "context": args.can_context}
    if chans:
        cfgs = {name: resolve_bus_config(args.interface, ch, args.bitrate, **opts) for name, ch in zip(names, chans)}
    else:
        base = resolve_bus_config(args.interface, None, args.bitrate, **opts)
        if len(names) > 1:
            raise ConfigError(f"the spec has {listing}: map them to channels with --channel "
                              f"{','.join('CH' + str(i + 1) for i in range(len(names)))}", field="channel", value=None)
        cfgs = {names[0]: base}
    for name, cfg in list(cfgs.items()):
        if cfg.bitrate is None:
            cfgs[name] = type(cfg)(cfg.interface, cfg.channel, spec.buses[name].bitrate, cfg.options)
    seen: dict[tuple, str] = {}
    for name, cfg in cfgs.items():
        key = (cfg.interface, str(cfg.channel))
        if key in seen:
            raise ConfigError(f"spec buses {seen[key]} and {name} are both mapped to {cfg.describe()}",
                              field="channel", value=cfg.channel)
        seen[key] = name
    return cfgs


# -- the live status ---------------------------------------------------------------------------------

_SHORT = {"BOOT": "BOOT", "PRE_OPERATIONAL": "PRE-OP", "OPERATIONAL": "OP", "FAULT": "FAULT"}


def _fault_names(spec, node) -> list[str]:
    bits = spec.faults.get(node.fault_group(), {})
    return [name for name, bit in bits.items() if node.faults >> bit & 1] or ([f"0x{node.faults:04X}"] if node.faults else [])


def plant_snapshot(plant, injector) -> dict:
    """Taken on the loop thread (the only one that may touch the nodes)."""
    nodes = []
    rejects = 0
    for n in plant.nodes:
        rejects += n.rx.e2e_crc_errors + n.rx.e2e_seq_errors
        nodes.append((n.name, n.state.name, _fault_names(plant.spec, n), n.estop_latched))
    active = [f"{f.kind}:{f.target}" for f in injector.active()] if injector is not None else []
    return {"nodes": nodes, "e2e_rejects": rejects, "injected_active": active}


def format_status(snap: dict, stats, rates: tuple[float, float]) -> str:
    parts = [f"{stats.t_s:7.1f} s"]
    parts.append(" ".join(f"{name} {_SHORT.get(state, state)}{'/ESTOP' if estop else ''}"
                          for name, state, _, estop in snap["nodes"]))
    parts.append(f"rx {rates[0]:.0f}/s tx {rates[1]:.0f}/s")
    faults = [f"{name}:{'+'.join(f)}" for name, _, f, _ in snap["nodes"] if f]
    parts.append("faults " + (" ".join(faults) if faults else "none"))
    parts.append(f"e2e rejects {snap['e2e_rejects']}")
    if snap["injected_active"]:
        parts.append("injecting " + " ".join(snap["injected_active"]))
    buses = []
    for b in stats.buses.values():
        errs = b.rx_errors + b.tx_errors + b.open_errors
        buses.append(f"{b.channel} {b.state}" + (f" ({errs} errors)" if errs else ""))
    parts.append(", ".join(buses))
    return " | ".join(parts)


# -- the command -------------------------------------------------------------------------------------

def run_plant(args: argparse.Namespace) -> int:
    import inspect
    import logging
    import queue

    from ammr.errors import ConfigError
    from ammr.firmware_spec import load_spec
    from ammr.plant_models.plant import RobotPlant
    from ammr.runtime.canbus import bus_factory, serve_remote
    from ammr.runtime.transports import can_bus_factory   # slcan opened as the bridge opens it
    from ammr.runtime.realtime import RealtimeRunner

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO if args.debug else logging.WARNING, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")
    if args.serve_public and not args.serve:
        raise ConfigError("--serve-public only goes with --serve HOST:PORT", field="serve_public", value=True)
    serve = parse_serve(args.serve) if args.serve else None
    if serve is not None and (args.interface or args.channel):
        raise ConfigError("--serve runs the plant on its own virtual bus: leave out --interface/--channel "
                          "(clients join with interface=remote, channel=ws://HOST:PORT/)", field="serve",
                          value=args.serve)
    if serve is not None:
        from ammr.runtime.canbus import is_loopback_host

        if not is_loopback_host(serve[0]) and not args.serve_public:
            raise ConfigError(f"--serve {args.serve}: {serve[0]} is not a loopback address; python-can-remote has no "
                              "authentication, so anyone who reaches the port could drive the robot. Add "
                              "--serve-public to allow it", field="serve", value=args.serve)

    files = spec_files(args)
    spec = load_spec(files["dbc"], files["behaviour"], files["robot"])
    cfgs = bus_configs(args, spec) if serve is None else {}

    plant_kwargs: dict = {"seed": args.seed}
    plant_params = inspect.signature(RobotPlant).parameters
    if files["field"] is not None:
        if "field" not in plant_params:  # pragma: no cover - the radiation field lands with the sensor board
            raise ConfigError("--field: this plant has no radiation field model", field="field", value=files["field"])
        from ammr.plant_models.plant import load_field

        plant_kwargs["field"] = load_field(files["field"])
    schedule = None
    if args.fault or args.scenario:
        from ammr.plant_models.faults import load_scenario, parse_faults

        schedule = parse_faults(args.fault, spec) if args.fault else None
        if args.scenario:
            sc = load_scenario(args.scenario, spec)
            schedule = sc if schedule is None else schedule + sc
    fmu = None
    servers = []
    runner = None
    try:
        if args.wheel_fmu:
            from ammr.plant_models.fmu import FmuDrive

            fmu = FmuDrive(args.wheel_fmu, spec.robot.drive, spec.robot.encoder)
            plant_kwargs["drive"] = fmu
        plant = RobotPlant(spec, **plant_kwargs)

        buses = {}
        lines = []
        if serve is not None:
            host, port = serve
            for i, name in enumerate(spec.buses):
                srv = serve_remote(host, port + i if port else 0, allow_public=args.serve_public)
                servers.append(srv)
                buses[name] = bus_factory(srv.virtual_config)
                lines.append(f"ammr plant: bus {name} served on {srv.url} "
                             f"(join with interface=remote, channel={srv.url})")
        else:
            for name, cfg in cfgs.items():
                buses[name] = can_bus_factory(cfg)
                lines.append(f"ammr plant: bus {name} on {cfg.describe()}")

        sender_of = {f.frame_id: f.sender for f in spec.frames.values()}.get
        runner = RealtimeRunner(plant.nodes, buses, advance=plant.advance, name="plant",
                                sender_of=lambda i: sender_of(i, ""), inline_rx=inline_rx(args),
                                rx_coalesce_s=args.rx_coalesce)
        injector = None
        events: queue.SimpleQueue = queue.SimpleQueue()
        if schedule is not None or args.control:
            from ammr.plant_models.faults import FaultInjector

            injector = FaultInjector(plant, schedule or [], spec=spec).attach(runner)
            injector.listeners.append(events.put)
        control = None

        with StopOnSignals() as signals:
            try:
                runner.start(args.duration)
                if args.control:
                    from ammr.plant_models.control import PlantControlServer

                    chost, cport = parse_serve(args.control)
                    control = PlantControlServer(plant, runner, injector, chost, cport)
                    lines.append(f"ammr plant: control on {control.address}")
                for line in lines:
                    print(line, flush=True)
                print(f"ammr plant: running {len(plant.nodes)} boards ({', '.join(n.name for n in plant.nodes)})"
                      + (f" for {args.duration:g} s" if args.duration is not None else "; Ctrl-C or SIGTERM stops")
                      + (f", {len(schedule)} fault(s) scheduled" if schedule is not None else ""), flush=True)
                mode = _status_loop(args, runner, plant, injector, events, signals)
            finally:
                if control is not None:
                    control.close()
                runner.stop()
        if runner.error is not None:
            raise runner.error
        st = runner.stats
        while mode != "off":   # fault events of the last moments
            try:
                _print_event(events.get_nowait())
            except queue.Empty:
                break
        if mode == "lines":  # the final state, for logs (the loop has ended: the nodes are ours to read)
            whole = max(st.t_s, 1e-6)
            print(format_status(plant_snapshot(plant, injector), st, (st.rx_frames / whole, st.tx_frames / whole)),
                  file=sys.stderr, flush=True)
        print(f"ammr plant: stopped after {st.t_s:.1f} s: rx {st.rx_frames} tx {st.tx_frames} frames, "
              f"bus errors {st.bus_errors}", file=sys.stderr, flush=True)
        return 0
    finally:
        if runner is not None:
            runner.stop()
        for srv in servers:
            srv.close()
        if fmu is not None:
            fmu.close()


def _print_event(ev) -> None:
    detail = f" ({ev.detail})" if ev.detail else ""
    sys.stderr.write(f"{ev.t_s:7.2f} s fault {ev.phase}: {ev.kind}:{ev.target}{detail}\n")
    sys.stderr.flush()


def _status_loop(args, runner, plant, injector, events, signals) -> str:
    """Until a signal, the end of --duration or the runner stopping: print fault events and the
    live status line on stderr."""
    import queue
    import time

    err = sys.stderr
    mode = args.status
    if mode == "auto":
        mode = "tty" if err.isatty() else "lines"
    interval = 0.5 if mode == "tty" else 5.0
    last_t = time.monotonic()
    st0 = runner.stats
    last_rx, last_tx = st0.rx_frames, st0.tx_frames
    next_status = last_t + 0.5
    width = 0
    while not signals.stop and not runner.wait(0.05):
        while True:
            try:
                ev = events.get_nowait()
            except queue.Empty:
                break
            if mode != "off":
                if width:
                    err.write("\r" + " " * width + "\r")
                    width = 0
                _print_event(ev)
        now = time.monotonic()
        if mode == "off" or now < next_status:
            continue
        try:
            snap = runner.call(lambda: plant_snapshot(plant, injector), timeout_s=1.0)
        except Exception:  # noqa: BLE001 - the runner is stopping; no status this time
            continue
        st = runner.stats
        dt = max(now - last_t, 1e-6)
        rates = ((st.rx_frames - last_rx) / dt, (st.tx_frames - last_tx) / dt)
        last_t, last_rx, last_tx = now, st.rx_frames, st.tx_frames
        line = format_status(snap, st, rates)
        if mode == "tty":
            pad = max(0, width - len(line))
            err.write("\r" + line + " " * pad)
            width = len(line)
        else:
            err.write(line + "\n")
        err.flush()
        next_status = now + interval
    if width:
        err.write("\n")
        err.flush()
    return mode
