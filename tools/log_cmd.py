"""``ammr log``: read a field-session log (an MCAP file written by
:class:`~ammr.bridge.recorder.McapRecorder`, or any ros2msg MCAP file).

- ``ammr log info FILE``: topics, message counts and rates, schemas, time span, metadata (like
  ``mcap info``).
- ``ammr log decode FILE [--topic T] [--limit N] [--full]``: one line per message; CAN frames
  decoded with the spec's codec into typed messages (E2E judged per topic, as a listener on the
  bus would), the other topics printed as JSON dicts, long strings (the URDF) cut short unless
  ``--full``.
- ``ammr log replay FILE``: the offline re-run of a session: the recorded raw rx frames go into a
  fresh :class:`~ammr.bridge.core.BridgeCore` at their recorded times; its odometry is compared
  with the recorded ``/odom``.
- ``ammr log repair FILE [-o OUT]``: a finished, indexed copy of a log cut short by a crash.
- ``ammr log import FILE`` / ``ammr log export FILE --to log|asc|blf``: CAN captures of other
  tools in and out (python-can's readers and writers).
- ``ammr log play FILE --interface I --channel C``: the frames onto a bus at their recorded timing.
- ``ammr log survey FILE``: the radiation survey (map, sources with uncertainties, report files).
- ``ammr log plot FILE [--out PNG|CSV]``: the odometry path and the dose rate along it
  (matplotlib, the ``[plot]`` extra; without it, a CSV).

A log that did not finish (the robot lost power) has no summary: every command then reads it
linearly as far as it goes and says so.
"""

from __future__ import annotations

import argparse
import datetime
import math
import sys
from pathlib import Path

# The library (reader, decoder, replay) lives beside the writer, in ammr.bridge.log_reader; the
# names stay importable from here for the CLI's users.
from ammr.bridge.log_reader import (MCAP_MAGIC, NEAREST_COVERAGE, CanDecoder, LogFile,  # noqa: F401
                                    MAX_STRING, ReplayResult, TopicInfo, _format_message, iter_decoded_lines,
                                    path_and_dose, replay, replay_matches, to_dict)
from ammr.errors import InputError
PLOT_EXTRA = "pip install 'ammr-hil[plot]'"
EXPORT_FORMATS_CLI = ("log", "asc", "blf")    # ammr.bridge.log_convert.EXPORT_FORMATS


def add_subparser(sub) -> None:
    from ammr.tools.spec_cmd import add_spec_arguments

    p = sub.add_parser("log",
                       help="field-session logs (MCAP): info, decode, replay, survey, plot, repair, import, export, play",
                       description="Read an MCAP log recorded by the bridge (ammr demo --record, the bridge "
                                   "runtime): summary, decoded messages, an offline re-run, a plot.")
    lsub = p.add_subparsers(dest="log_command", metavar="ACTION")
    lsub.required = True

    q = lsub.add_parser("info", help="topics, counts, schemas, time span (like mcap info)")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.set_defaults(func=run_info)

    q = lsub.add_parser("decode", help="one line per message: CAN frames decoded with the spec, topics as dicts")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.add_argument("--topic", metavar="T", action="append",
                   help="only this topic (repeatable; default: all)")
    q.add_argument("--limit", metavar="N", type=_nonneg_int, help="print at most N messages")
    q.add_argument("--full", action="store_true",
                   help=f"print long strings whole (default: cut after {MAX_STRING} characters, e.g. the URDF "
                        "on /robot_description)")
    add_spec_arguments(q)
    q.set_defaults(func=run_decode)

    q = lsub.add_parser("replay", help="re-run the bridge on the recorded rx frames; compare with /odom",
                        description="Feed the recorded raw rx CAN frames into a fresh BridgeCore at their recorded "
                                    "times (simulated clock) and compare its odometry with the recorded /odom. "
                                    "Exit 1 if they differ by more than the tolerance.")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.add_argument("--odometry", action="store_true", help="print every replayed odometry sample")
    q.add_argument("--tolerance", metavar="M", type=float, default=1e-9,
                   help="largest position difference (m) still a match (default 1e-9)")
    add_spec_arguments(q)
    q.set_defaults(func=run_replay)

    q = lsub.add_parser("repair", help="write a finished, indexed copy of a log that did not finish (a crash)",
                        description="Read FILE as far as it goes (a crash leaves no summary and maybe a torn last "
                                    "chunk) and write a finished, indexed copy that every MCAP reader opens: "
                                    "schemas, channels, messages, metadata and attachments in file order, through "
                                    "mcap's own writer. Exit 0; the source is never changed.")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.add_argument("-o", "--out", metavar="OUT", help="the copy (default: FILE's stem + .repaired.mcap)")
    q.set_defaults(func=run_repair)

    q = lsub.add_parser("import", help="a CAN capture of another tool (candump .log, .asc, .blf, .trc, .csv) -> MCAP",
                        description="Read a CAN capture with python-can (candump -L .log, Vector .asc/.blf, PCAN "
                                    ".trc, python-can .csv) and write the project's MCAP layout: every frame on "
                                    "/can/<bus>/rx|tx, and the topics a fresh bridge core derives from the rx frames "
                                    "(as ammr log replay does), so the capture opens in Foxglove like a session log.")
    q.add_argument("file", metavar="FILE", help="the capture")
    q.add_argument("-o", "--out", metavar="OUT.mcap", help="the log (default: FILE with .mcap)")
    q.add_argument("--map", metavar="CH=BUS", action="append", default=[],
                   help="the capture's channel CH is the spec's bus BUS (repeatable; default: same name, a number "
                        "is the spec's bus of that index, any other name the next free bus)")
    q.add_argument("--direction", choices=("spec", "file"), default="spec",
                   help="rx/tx: spec (tx if the host sends the ID; default) or file (the capture's own flag)")
    q.add_argument("--raw-only", action="store_true", help="only the raw frames, no derived topics")
    add_can_layout_option(q)
    add_spec_arguments(q)
    q.set_defaults(func=run_import)

    q = lsub.add_parser("export", help="the raw CAN frames of a log -> candump .log, .asc or .blf",
                        description="Write the raw CAN frames of an MCAP log with python-can's writers: candump -L "
                                    "(.log, channel = bus name, R/T flag), Vector ASC or BLF (channel = the bus's "
                                    "index in the spec's order + 1, Rx/Tx).")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.add_argument("--to", choices=EXPORT_FORMATS_CLI, required=True, help="the format")
    q.add_argument("-o", "--out", metavar="OUT", help="the file (default: FILE with the format's suffix)")
    q.add_argument("--direction", choices=("both", "rx", "tx"), default="both", help="which frames (default both)")
    q.set_defaults(func=run_export)

    q = lsub.add_parser("play", help="the recorded frames onto a CAN bus at their recorded timing (like canplayer)",
                        description="Send the raw CAN frames of a log onto a python-can bus at their recorded timing "
                                    "(a speed factor, a time window, a filter by board or direction), like canplayer "
                                    "and rosbag play: a field session drives a bench. Default: the boards' frames "
                                    "(rx) only -- playing the host's commands too would fight a live bridge.")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.add_argument("-i", "--interface", metavar="NAME", help="python-can interface (default: python-can config)")
    q.add_argument("-c", "--channel", metavar="CH", action="append",
                   help="channel of each bus of the log, in the spec's order ('can0' or 'can0,can1')")
    q.add_argument("-b", "--bitrate", metavar="BIT/S", type=int, help="bitrate passed to the interface")
    q.add_argument("--speed", metavar="F", type=float, default=1.0, help="pace factor (2: twice as fast; default 1)")
    q.add_argument("--start", metavar="S", type=float, help="from this recording time t_s (s; default: the start)")
    q.add_argument("--end", metavar="S", type=float, help="up to this recording time t_s (s; default: the end)")
    q.add_argument("--board", metavar="NODE", action="append",
                   help="only frames sent by this node of the spec (wheel, arm, sensor, host; repeatable)")
    q.add_argument("--direction", choices=("rx", "tx", "both"), default="rx",
                   help="rx: the boards' frames (default), tx: the host's, both")
    q.add_argument("--loop", metavar="N", type=_nonneg_int, default=1, help="play N times (0: until Ctrl-C)")
    add_spec_arguments(q)
    q.set_defaults(func=run_play)

    q = lsub.add_parser("survey", help="the radiation survey: dose-rate map, source position and strength",
                        description="The radiation survey of a log: the dose readings at the detector's positions, "
                                    "an interpolated dose-rate map, the source(s) located by a maximum-likelihood "
                                    "fit (inverse square + background, Poisson counts) with uncertainties, invalid "
                                    "readings (warming up, over range, fault) kept apart. Writes PREFIX.csv, "
                                    "PREFIX.geojson and (with matplotlib) PREFIX.png. Needs scipy.")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.add_argument("--out", metavar="PREFIX", help="report files' prefix (default: FILE without .mcap + .survey)")
    q.add_argument("--max-sources", metavar="N", type=int, default=3, help="most sources to fit (default 3)")
    q.add_argument("--no-png", action="store_true", help="no PNG even with matplotlib")
    add_spec_arguments(q)
    q.set_defaults(func=run_survey)

    q = lsub.add_parser("plot", help="odometry path and dose rate along it (PNG with matplotlib, else CSV)")
    q.add_argument("file", metavar="FILE", help="the MCAP log")
    q.add_argument("--out", metavar="PATH",
                   help="output file: .png/.svg/.pdf (needs matplotlib: the [plot] extra) or .csv "
                        "(default: FILE with .png, or .csv without matplotlib)")
    q.set_defaults(func=run_plot)


def add_can_layout_option(p) -> None:
    """``--can-layout frames|batch``: the raw frames in the MCAP log (McapRecorder's can_layout)."""
    p.add_argument("--can-layout", choices=("frames", "batch"), default="frames",
                   help="raw CAN frames in the log: frames (one can_msgs/Frame per frame on /can/<bus>/rx|tx; "
                        "default) or batch (one ammr_msgs/CanFrameBatch per bus, direction and 0.25 s chunk on "
                        "/can/<bus>/rx|tx/batch: ~1/2 the file at a saturated bus; every `ammr log` command reads "
                        "both)")


def _pipe_safe(fn):
    """``ammr log decode FILE | head``: a closed pipe ends the command quietly."""
    import functools

    @functools.wraps(fn)
    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except BrokenPipeError:
            import os

            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())   # no second error when Python flushes stdout at exit
            return 0
    return run


def _nonneg_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{text} must be >= 0")
    return n


# =============================================================================================
# Reading










def _load_spec(args: argparse.Namespace):
    if getattr(args, "dbc", None) or getattr(args, "behaviour", None) or getattr(args, "robot", None):
        from ammr.firmware_spec import load_spec

        return load_spec(args.dbc, args.behaviour, args.robot)
    from ammr.firmware_spec import default_spec

    return default_spec()


# =============================================================================================
# info
def _iso(ns: int) -> str:
    dt = datetime.datetime.fromtimestamp(ns // 1_000_000_000, tz=datetime.UTC)
    return dt.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns % 1_000_000_000:09d}Z"


def format_info(log: LogFile) -> str:
    topics = log.topics()
    size = log.path.stat().st_size
    lines = [f"file:        {log.path} ({_size(size)})",
             f"library:     {log.header.library}",
             f"profile:     {log.header.profile or '(none)'}"]
    if not log.finished:
        lines.append("status:      unfinished (no summary section: the recording did not finish)")
    total = sum(t.count for t in topics.values())
    stats = log.summary.statistics if log.summary is not None else None
    if stats is not None and total:
        start, end = stats.message_start_time, stats.message_end_time
    else:
        firsts = [t.first_ns for t in topics.values() if t.first_ns is not None]
        lasts = [t.last_ns for t in topics.values() if t.last_ns is not None]
        start, end = (min(firsts), max(lasts)) if firsts else (0, 0)
    dur = (end - start) / 1e9
    lines.append(f"messages:    {total}")
    if total:
        lines += [f"duration:    {dur:.6f} s",
                  f"start:       {_iso(start)} (t = {log.t_s(start):.6f} s)",
                  f"end:         {_iso(end)} (t = {log.t_s(end):.6f} s)"]
    if log.summary is not None and log.summary.chunk_indexes:
        comp: dict[str, int] = {}
        for ci in log.summary.chunk_indexes:
            comp[ci.compression or "none"] = comp.get(ci.compression or "none", 0) + 1
        lines.append("compression: " + ", ".join(f"{k}: {v} chunk{'s' if v != 1 else ''}" for k, v in comp.items()))
    width = max((len(t) for t in topics), default=5)
    lines.append(f"channels:    {len(topics)}")
    from ammr.bridge.log_reader import batch_frame_counts

    batched = batch_frame_counts(log)      # can_layout "batch": the frames in the batches
    for t in topics.values():
        rate = f"{t.count / dur:9.2f} Hz" if dur > 0 else " " * 12
        n = batched.get(t.topic)
        frames = "" if n is None else f"  ({n} frames" + (f", {n / dur:.2f}/s)" if dur > 0 else ")")
        lines.append(f"  {t.topic:<{width}}  {t.count:8d} msgs {rate}  : {t.schema} [{t.encoding}]{frames}")
    schemas = sorted({(t.schema, t.encoding) for t in topics.values()})
    lines.append(f"schemas:     {len(schemas)}")
    for name, enc in schemas:
        lines.append(f"  {name} [{enc}]")
    if log.metadata:
        lines.append(f"metadata:    {len(log.metadata)}")
        for name, data in log.metadata.items():
            lines.append(f"  {name}:")
            for k, v in data.items():
                lines.append(f"    {k}: {v}")
    return "\n".join(lines)


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"


@_pipe_safe
def run_info(args: argparse.Namespace) -> int:
    with LogFile(args.file) as log:
        print(format_info(log))
        log.warn_truncated()
    return 0


# =============================================================================================
# decode




@_pipe_safe
def run_decode(args: argparse.Namespace) -> int:
    spec = _load_spec(args)
    with LogFile(args.file) as log:
        topics = log.check_topics(args.topic)
        n = 0
        out = sys.stdout
        if args.limit != 0:
            for line in iter_decoded_lines(log, spec, topics, max_string=None if args.full else MAX_STRING):
                out.write(line + "\n")
                n += 1
                if args.limit is not None and n >= args.limit:
                    break
        log.warn_truncated()
    return 0


# =============================================================================================
# replay






def format_replay(log: LogFile, res: ReplayResult, tolerance: float) -> str:
    lines = [f"ammr log replay — {log.path}",
             f"  fed {res.frames} rx frames to a fresh bridge (odometry method {res.method})",
             (f"  bridge output: {len(res.odometry)} odometry samples, {res.joints} joint states, {res.imu} IMU "
              f"samples, {res.dose} dose readings, {len(res.events)} events")]
    rejects = {k: v for k, v in res.rx.items() if k not in ("frames",) and v}
    lines.append("  rejects: " + (", ".join(f"{k} {v}" for k, v in rejects.items()) or "none"))
    if res.final_pose is not None:
        x, y, yaw = res.final_pose
        lines.append(f"  final pose: x {x:.6f} m, y {y:.6f} m, yaw {yaw:.6f} rad ({math.degrees(yaw):.3f} deg)")
    if res.recorded:
        verdict = "MATCH" if replay_matches(res, tolerance) else "DIFFERENT"
        if res.compared or not res.nearest:
            lines.append(f"  vs recorded /odom: {res.compared} of {res.recorded} samples compared stamp by stamp, max "
                         f"position difference {res.max_position_error_m:.3e} m, max yaw difference "
                         f"{res.max_yaw_error_rad:.3e} rad, {res.unmatched} unmatched -> {verdict} "
                         f"(tolerance {tolerance:g} m)")
        else:
            lines.append(f"  vs recorded /odom: no stamp in common (the rx frames were probably stamped by a bus "
                         f"sniffer, not by the bridge); paired by nearest time: {res.nearest} of {res.recorded} samples within "
                         f"{res.nearest_max_dt_s * 1e3:.3f} ms, max position difference "
                         f"{res.nearest_max_position_error_m:.3e} m -> {verdict} (tolerance {tolerance:g} m; "
                         f"at least {NEAREST_COVERAGE:.0%} must pair)")
        if res.outside:
            lines.append(f"  ({res.outside} replayed samples fall outside the span of the recorded /odom)")
    else:
        lines.append("  no recorded /odom to compare with")
    return "\n".join(lines)


#: With no stamp in common, this share of the recorded samples must pair by nearest time.




def run_replay(args: argparse.Namespace) -> int:
    spec = _load_spec(args)
    with LogFile(args.file) as log:
        res = replay(log, spec)
        if args.odometry:
            for t, x, y, yaw, vx, vy, wz in res.odometry:
                print(f"{t:12.6f}  x {x:+.6f}  y {y:+.6f}  yaw {yaw:+.6f}  vx {vx:+.4f}  vy {vy:+.4f}  wz {wz:+.4f}")
        print(format_replay(log, res, args.tolerance))
        log.warn_truncated()
    return 0 if replay_matches(res, args.tolerance) else 1


# =============================================================================================
# repair
def run_repair(args: argparse.Namespace) -> int:
    from ammr.bridge.log_convert import repair

    res = repair(args.file, args.out)
    if res.was_finished:
        how = "it was finished already: copied" + (f", less {len(res.skipped_chunks)} chunk(s)" if res.skipped_chunks else "")
    else:
        how = (f"read {res.readable_bytes} of {res.source_bytes} bytes"
               + (f" (stopped at: {res.error})" if res.error and res.readable_bytes < res.source_bytes else ""))
    print(f"wrote {res.out}: {res.messages} messages on {res.channels} channels, {res.schemas} schemas, "
          f"{res.metadata} metadata, {res.attachments} attachments; {how}")
    for at, why in res.skipped_chunks:
        print(f"warning: left out the chunk at byte {at}, whose records do not read ({why})", file=sys.stderr)
    return 0


# =============================================================================================
# import / export
def _parse_map(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        ch, sep, bus = item.partition("=")
        if not sep or not ch or not bus:
            raise InputError(f"--map {item!r}: expected CH=BUS (e.g. vcan0=can0)", field="map", value=item)
        out[ch] = bus
    return out


def run_import(args: argparse.Namespace) -> int:
    from ammr.bridge.log_convert import import_can_log

    res = import_can_log(args.file, args.out, _load_spec(args), channel_map=_parse_map(args.map),
                         direction=args.direction, derive=not args.raw_only, can_layout=args.can_layout)
    derived = {k: v for k, v in res.counts.items() if not k.startswith("/can/") and v}
    print(f"wrote {res.out}: {res.frames} frames ({res.rx} rx, {res.tx} tx; {res.skipped} error/remote/FD frames "
          f"skipped) over {res.duration_s:.3f} s from {res.format} {res.source}; channels "
          + ", ".join(f"{k or '(none)'} -> {v}" for k, v in res.channels.items())
          + ("; derived " + ", ".join(f"{k} {v}" for k, v in derived.items()) if derived else ""))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from ammr.bridge.log_convert import export_can_log

    dirs = ("rx", "tx") if args.direction == "both" else (args.direction,)
    out, n = export_can_log(args.file, args.to, args.out, directions=dirs)
    print(f"wrote {out}: {n} frames ({args.to})")
    return 0


# =============================================================================================
# play
def run_play(args: argparse.Namespace) -> int:
    import itertools

    from ammr.bridge.log_play import Player, schedule, select_frames
    from ammr.bridge.log_reader import iter_can_frames
    from ammr.runtime.canbus import close_bus
    from ammr.runtime.transports import open_can_bus, resolve_host_buses
    from ammr.tools._args import StopOnSignals
    from ammr.tools.plant_cmd import split_channels

    spec = _load_spec(args)
    dirs = ("rx", "tx") if args.direction == "both" else (args.direction,)
    with LogFile(args.file) as log:
        frames = select_frames(iter_can_frames(log), spec, start_s=args.start, end_s=args.end, boards=args.board,
                               directions=dirs)
        log.warn_truncated()
    plan = schedule(frames, args.speed)
    if not plan:
        raise InputError(f"{args.file}: no frame matches (window {args.start}..{args.end} s, boards "
                         f"{args.board or 'all'}, direction {args.direction})", field="FILE", value=args.file)
    cfgs = resolve_host_buses(spec, args.interface, split_channels(args.channel) or None, args.bitrate)
    buses = {name: open_can_bus(cfg) for name, cfg in cfgs.items()}
    total = plan[-1][0]
    print(f"ammr log play: {len(plan)} frames over {total:.3f} s (speed {args.speed:g}) onto "
          + ", ".join(f"{n}={c.describe()}" for n, c in cfgs.items()), flush=True)
    sent = errors = late = 0
    worst = 0.0
    try:
        player = Player(buses)
        with StopOnSignals() as signals:
            for _ in (itertools.count() if args.loop == 0 else range(args.loop)):
                if signals.stop:
                    break
                st = player.play(plan, keep_lateness=False, stop=lambda: signals.stop)
                sent, errors, late, worst = sent + st.sent, errors + st.errors, late + st.late, max(worst, st.max_late_s)
    finally:
        for b in buses.values():
            close_bus(b)
    print(f"ammr log play: sent {sent} frames, {errors} send errors, {late} more than 5 ms late (max "
          f"{worst * 1e3:.1f} ms)", flush=True)
    return 0 if errors == 0 else 1


# =============================================================================================
# survey
def run_survey(args: argparse.Namespace) -> int:
    import json

    from ammr.bridge import survey

    spec = _load_spec(args)
    src = Path(args.file)
    with LogFile(src) as log:
        sv = survey.survey_log(log, spec, max_sources=args.max_sources)
        log.warn_truncated()
    prefix = Path(args.out) if args.out else src.with_name(src.stem + ".survey")
    written = [prefix.with_name(prefix.name + ".csv"), prefix.with_name(prefix.name + ".geojson")]
    survey.write_csv(sv, written[0], str(src))
    written[1].write_text(json.dumps(survey.geojson(sv, str(src)), indent=1) + "\n")
    if not args.no_png:
        if _have_matplotlib():
            written.append(prefix.with_name(prefix.name + ".png"))
            survey.write_png(sv, written[-1], str(src))
        else:
            print(f"note: matplotlib is not installed ({PLOT_EXTRA} for the PNG): CSV and GeoJSON only",
                  file=sys.stderr)
    print(survey.format_survey(sv, str(src)))
    print("  wrote " + ", ".join(map(str, written)))
    return 0


# =============================================================================================
# plot


def write_plot_csv(out: Path, path: list, dose: list, source: Path) -> None:
    import csv

    with open(out, "w", newline="") as f:
        f.write(f"# ammr log plot: {source}\n")
        w = csv.writer(f)
        w.writerow(["kind", "t_s", "x_m", "y_m", "yaw_rad", "dose_rate_usv_h", "dose_range", "dose_status"])
        for t, x, y, yaw in path:
            w.writerow(["odom", repr(t), repr(x), repr(y), repr(yaw), "", "", ""])
        for t, x, y, rate, rng, status in dose:
            w.writerow(["dose", repr(t), repr(x), repr(y), "", repr(rate), rng, status])


def write_plot_png(out: Path, path: list, dose: list, source: Path) -> None:
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, no global state

    fig = Figure(figsize=(12, 5.5), layout="constrained")
    ax, ax2 = fig.subplots(1, 2, width_ratios=[1.2, 1])
    if path:
        ax.plot([p[1] for p in path], [p[2] for p in path], color="0.35", lw=1.2, label="odometry (odom)")
        ax.plot([path[0][1]], [path[0][2]], "o", color="green", label="start")
        ax.plot([path[-1][1]], [path[-1][2]], "s", color="black", label="end")
    if dose:
        sc = ax.scatter([d[1] for d in dose], [d[2] for d in dose], c=[d[3] for d in dose], cmap="inferno",
                        s=36, zorder=3, label="dose rate")
        fig.colorbar(sc, ax=ax, label="dose rate (µSv/h)")
        ax2.plot([d[0] for d in dose], [d[3] for d in dose], ".-", color="tab:red")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title("path and dose rate along it")
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("dose rate (µSv/h)")
    ax2.grid(True, alpha=0.3)
    ax2.set_title("dose rate")
    fig.suptitle(str(source.name))
    fig.savefig(out, dpi=110)


def _have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def run_plot(args: argparse.Namespace) -> int:
    src = Path(args.file)
    with LogFile(src) as log:
        path, dose = path_and_dose(log)
        log.warn_truncated()
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() == ".csv":
        write_plot_csv(out, path, dose, src)
    elif _have_matplotlib():
        out = out or src.with_suffix(".png")
        write_plot_png(out, path, dose, src)
    elif out is not None:
        raise InputError(f"writing {out} needs matplotlib, which is not installed: {PLOT_EXTRA} "
                         f"(or --out {out.with_suffix('.csv')} for a CSV)", field="out", value=str(out))
    else:
        out = src.with_suffix(".csv")
        print(f"note: matplotlib is not installed ({PLOT_EXTRA} for a PNG): writing a CSV", file=sys.stderr)
        write_plot_csv(out, path, dose, src)
    print(f"wrote {out} ({len(path)} odometry samples, {len(dose)} dose readings)")
    return 0
