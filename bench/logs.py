"""Field logs: what recording costs at a saturated bus, and how fast a log is replayed,
imported and exported -- each against a baseline measured in the same run.

(a) **Recording** a saturated 1 Mbit/s bus (~9,000 frames/s) plus the decoded topics: the
    plant's traffic to and from the host, recorded in lockstep with every topic the bridge
    derives, then time-compressed to ``--rate`` frames/s (the decoded topics come ``--rate /
    2200`` times faster too, so the decoded share is conservative). Figures: CPU share of one core
    (CPU s per s of bus time) and file size per hour. Baselines: mcap_ros2's writer (a dict per
    message, its own CDR encoder) and mcap's plain ``Writer`` (one ``add_message`` per frame,
    the payload pre-encoded, size-only 1 MiB zstd chunks) on the same messages. Beside ours
    (one can_msgs/Frame per frame), the same session with ``can_layout="batch"`` (one
    ammr_msgs/CanFrameBatch per bus, direction and chunk), the decoded topics recorded alone (the
    split of the size), and, as a size figure, both layouts with the decoded topics at the
    session's own rate instead of ``k`` times faster.
(b) **Offline replay** (``ammr.bridge.log_reader.replay``: read the file, parse the frames, run a
    fresh core, compare with /odom) against the bridge core alone on the same frames in memory
    (``BridgeCore.on_frame``): target >= 50 % of the core's speed. **Import** (candump -L .log ->
    MCAP with the derived topics) and **export** (MCAP -> .log/.asc/.blf) in frames/s on the
    same session; replay and reading of the batched log of the same session too.

    python bench/logs.py [--seconds 6] [--rate 9000] [--repeats 3] [--no-record]
"""

from __future__ import annotations

import argparse
import dataclasses

import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _util import machine, print_table  # noqa: E402


def session(seconds: float, seed: int):
    """Frames seen on the bus (t, sender, Frame) and the decoded samples [(t, topic, value)]."""
    import math

    from ammr.hil_tests.rig import LockstepRig

    rig = LockstepRig(seed=seed)
    samples = []
    for topic in ("odometry", "joints", "imu", "dose", "event"):
        rig.core.subscribe(topic, lambda v, topic=topic: samples.append((topic, v)))
    rig.start()
    q0 = (0.1, -1.2, 1.2, -1.57, -1.57, 0.2)
    t0 = rig.t_s
    while rig.t_s < t0 + seconds:
        t = rig.t_s - t0
        rig.command(rig.core.set_twist, 0.4 * math.cos(0.5 * t), 0.2, 0.3 * math.sin(0.3 * t))
        rig.command(rig.core.set_joint_targets, (q0[0] + 0.3 * math.sin(t),) + q0[1:])
        rig.run_for(0.02)
    frames = [(s.t_s, s.sender, s.frame) for s in rig.frames]
    return rig.spec, frames, samples, rig


def _t(topic: str, v) -> float:
    return v.time_s if topic == "odometry" else v.t_s


def _scaled(v, topic: str, k: float):
    if topic == "odometry":
        return dataclasses.replace(v, time_s=v.time_s / k)
    return dataclasses.replace(v, t_s=v.t_s / k)


def _shifted(v, topic: str, dt: float):
    if topic == "odometry":
        return dataclasses.replace(v, time_s=v.time_s + dt)
    return dataclasses.replace(v, t_s=v.t_s + dt)


def bench_record(args, spec, frames, samples, rig) -> dict:
    from mcap.writer import Writer
    from mcap_ros2.writer import Writer as Ros2Writer

    from ammr.bridge.recorder import McapRecorder
    from ammr.bridge.ros2_schemas import SCHEMAS
    from ammr.protocol.frame import Frame

    span = frames[-1][0] - frames[0][0]
    k = args.rate / (len(frames) / span)          # time compression to the wanted frame rate
    items = [(t / k, 0, (sender, Frame(f.arbitration_id, f.data, t / k, f.channel))) for t, sender, f in frames]
    items += [(_t(topic, v) / k, 1, (topic, _scaled(v, topic, k))) for topic, v in samples]
    items.sort(key=lambda x: (x[0], x[1]))
    bus_s = span / k
    n_frames = len(frames)
    n_dec = len(items) - n_frames
    out = {"bus_s": bus_s, "frames": n_frames, "decoded": n_dec, "k": k}
    # The decoded topics at the session's own rate instead (not k times faster): those of the
    # session's first bus_s seconds, moved onto the compressed frames' span (a size figure only).
    first = frames[0][0]
    shift = first / k - first
    own_rate = [x for x in items if x[1] == 0]
    own_rate += [(_t(topic, v) + shift, 1, (topic, _shifted(v, topic, shift))) for topic, v in samples
                 if first <= _t(topic, v) <= first + bus_s]
    own_rate.sort(key=lambda x: (x[0], x[1]))
    st = rig.core.state()

    def run_ours(path, level=None, layout="frames", feed=items):
        kw = {} if level is None else {"zstd_level": level}
        kw["can_layout"] = layout
        rec = McapRecorder(path, spec, t0_unix_ns=1_700_000_000_000_000_000, **kw)
        fns = {"odometry": rec.record_odometry, "joints": rec.record_joints, "imu": rec.record_imu,
               "dose": rec.record_dose, "event": rec.record_event}
        next_diag = 0.0
        tap = rec.tap
        for t, kind, (a, b) in feed:
            if kind == 0:
                tap(a, b)
            else:
                fns[a](b)
                if t >= next_diag:
                    rec.record_diagnostics(dataclasses.replace(st, t_s=t))
                    next_diag = t + 1.0
        rec.finish()
        assert rec.error is None, rec.error
        return sum(rec.counts.values())

    # Payloads for the baselines: exactly the bytes our recorder wrote, read back from its file.
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "ours.mcap"
        cpu = []
        for _ in range(args.repeats):
            t0 = time.process_time()
            n_msgs = run_ours(p)
            cpu.append(time.process_time() - t0)
        out["ours_cpu_s"] = min(cpu)
        out["ours_bytes"] = p.stat().st_size
        out["messages"] = n_msgs
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        # where the bytes go: compressed chunks, message indexes (16 bytes per message, not
        # compressed: Foxglove's indexed reader finds every message through them), the rest
        out.update(_bytes_split(p, ""))
        # the raw frames batched (can_layout="batch"): the same session, the same run
        qb = Path(d) / "ours-batch.mcap"
        cpu = []
        for _ in range(args.repeats):
            t0 = time.process_time()
            out["batch_messages"] = run_ours(qb, layout="batch")
            cpu.append(time.process_time() - t0)
        out["batch_cpu_s"] = min(cpu)
        out["batch_bytes"] = qb.stat().st_size
        out.update(_bytes_split(qb, "batch_"))
        # the decoded topics alone (no raw frames), for the split of the batched file's size
        qd = Path(d) / "ours-decoded.mcap"
        run_ours(qd, feed=[x for x in items if x[1] == 1])
        out["decoded_bytes"] = qd.stat().st_size
        for layout in ("frames", "batch"):
            qo = Path(d) / f"ours-own-rate-{layout}.mcap"
            run_ours(qo, layout=layout, feed=own_rate)
            out[f"own_rate_{layout}_bytes"] = qo.stat().st_size
        run_ours(qd, feed=[x for x in own_rate if x[1] == 1])
        out["own_rate_decoded_bytes"] = qd.stat().st_size
        out["own_rate_decoded"] = sum(1 for x in own_rate if x[1] == 1)
        out["levels"] = {}
        for level in args.levels:
            q = Path(d) / f"ours-{level}.mcap"
            cpu = []
            for _ in range(args.repeats):
                t0 = time.process_time()
                run_ours(q, level)
                cpu.append(time.process_time() - t0)
            out["levels"][level] = (min(cpu), q.stat().st_size)

        with open(p, "rb") as f:
            r = make_reader(f, decoder_factories=[DecoderFactory()])
            msgs = [(ch.topic, sch.name, m.log_time, m.data, dec) for sch, ch, m, dec
                    in r.iter_decoded_messages(log_time_order=False)]

        def plain(path):
            with open(path, "wb") as f:
                w = Writer(f)
                w.start(profile="ros2")
                sids = {name: w.register_schema(name, "ros2msg", text.encode()) for name, text in SCHEMAS.items()}
                cids = {}
                for topic, sname, lt, data, _ in msgs:
                    cid = cids.get(topic)
                    if cid is None:
                        cid = cids[topic] = w.register_channel(topic, "cdr", sids[sname])
                    w.add_message(cid, lt, data, lt)
                w.finish()

        def to_dict(obj):
            slots = getattr(type(obj), "__slots__", None)
            if slots and not isinstance(obj, (str, bytes)):
                return {s: to_dict(getattr(obj, s)) for s in slots}
            if isinstance(obj, list):
                return [to_dict(x) for x in obj]
            return obj

        dicts = [(topic, sname, lt, to_dict(dec)) for topic, sname, lt, _, dec in msgs]

        def ros2(path):
            with open(path, "wb") as f:
                w = Ros2Writer(f)
                schemas = {name: w.register_msgdef(name, text) for name, text in SCHEMAS.items()}
                for topic, sname, lt, dct in dicts:
                    w.write_message(topic, schemas[sname], dct, log_time=lt, publish_time=lt)
                w.finish()

        for name, fn in (("plain", plain), ("ros2", ros2)):
            q = Path(d) / f"{name}.mcap"
            cpu = []
            for _ in range(args.repeats):
                t0 = time.process_time()
                fn(q)
                cpu.append(time.process_time() - t0)
            out[f"{name}_cpu_s"] = min(cpu)
            out[f"{name}_bytes"] = q.stat().st_size

    return out


def _bytes_split(path: Path, prefix: str) -> dict:
    """Where a file's bytes go: compressed chunks, their records uncompressed, message indexes."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        sm = make_reader(f).get_summary()
    return {f"{prefix}chunk_bytes": sum(c.compressed_size for c in sm.chunk_indexes),
            f"{prefix}chunk_raw_bytes": sum(c.uncompressed_size for c in sm.chunk_indexes),
            f"{prefix}index_bytes": sum(c.message_index_length for c in sm.chunk_indexes)}


def bench_replay(args, spec, frames) -> dict:
    from ammr.bridge.core import BridgeCore
    from ammr.bridge.log_convert import export_can_log, import_can_log
    from ammr.bridge.log_reader import LogFile, iter_can_frames, replay
    from ammr.bridge.recorder import McapRecorder

    out = {}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "session.mcap"
        rec = McapRecorder(path, spec, t0_unix_ns=1_700_000_000_000_000_000)
        bpath = Path(d) / "session-batch.mcap"         # the same session, can_layout="batch"
        brec = McapRecorder(bpath, spec, t0_unix_ns=1_700_000_000_000_000_000, can_layout="batch")
        core = BridgeCore(spec)
        rec.attach(core)
        brec.attach(core)
        rx = []
        for t, sender, f in frames:
            rec.tap(sender, f)
            brec.tap(sender, f)
            if sender != "host":
                rx.append(f)
                core.on_frame(f)
        rec.finish()
        brec.finish()
        n = len(rx)
        out["rx"] = n
        # interleaved rounds (a busy spell of the machine hits every figure alike): the core alone
        # in memory (a fresh core per pass), a replay, its fixed part (a fresh core -- its codec
        # is compiled -- and the file opened), reading the frames alone (file -> CanRecord)
        best = {"core": [], "replay": [], "fixed": [], "read": [], "replay_batch": [], "read_batch": []}
        for _ in range(args.repeats):
            c = BridgeCore(spec)
            of = c.on_frame
            t0 = time.process_time()
            for f in rx:
                of(f)
            best["core"].append(time.process_time() - t0)
            t0 = time.process_time()
            with LogFile(path) as log:
                res = replay(log, spec)
            best["replay"].append(time.process_time() - t0)
            assert res.frames == n and res.compared == res.recorded > 0 and res.max_position_error_m == 0.0
            t0 = time.process_time()
            BridgeCore(spec)
            with LogFile(path) as log:
                log.topics()
            best["fixed"].append(time.process_time() - t0)
            t0 = time.process_time()
            with LogFile(path) as log:
                m = sum(1 for _ in iter_can_frames(log, ["/can/can0/rx"]))
            best["read"].append(time.process_time() - t0)
            t0 = time.process_time()
            with LogFile(bpath) as log:
                bres = replay(log, spec)
            best["replay_batch"].append(time.process_time() - t0)
            assert bres.frames == n and bres.odometry == res.odometry and bres.max_position_error_m == 0.0
            t0 = time.process_time()
            with LogFile(bpath) as log:
                mb = sum(1 for _ in iter_can_frames(log, ["/can/can0/rx/batch"]))
            best["read_batch"].append(time.process_time() - t0)
            assert mb == m
        out["core_hz"] = n / min(best["core"])
        out["replay_hz"] = n / min(best["replay"])
        out["replay_fixed_s"] = min(best["fixed"])
        out["replay_marginal_hz"] = n / max(1e-9, min(best["replay"]) - min(best["fixed"]))
        out["read_hz"] = m / min(best["read"])
        out["replay_batch_hz"] = n / min(best["replay_batch"])
        out["read_batch_hz"] = m / min(best["read_batch"])
        nall = len(frames)
        out["all"] = nall
        for fmt in ("log", "asc", "blf"):
            best = []
            for _ in range(args.repeats):
                t0 = time.process_time()
                export_can_log(path, fmt, Path(d) / f"x.{fmt}")
                best.append(time.process_time() - t0)
            out[f"export_{fmt}_hz"] = nall / min(best)
        best = []
        for _ in range(args.repeats):
            t0 = time.process_time()
            import_can_log(Path(d) / "x.log", Path(d) / "imported.mcap", spec)
            best.append(time.process_time() - t0)
        out["import_hz"] = nall / min(best)
        best = []
        for _ in range(args.repeats):
            t0 = time.process_time()
            import_can_log(Path(d) / "x.log", Path(d) / "imported-batch.mcap", spec, can_layout="batch")
            best.append(time.process_time() - t0)
        out["import_batch_hz"] = nall / min(best)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="lockstep session length (default 20)")
    ap.add_argument("--rate", type=float, default=9000.0, help="bus frames/s to record at (default 9000)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--levels", default="1,9", help="other zstd levels to record at (default 1,9; '' for none)")
    ap.add_argument("--no-record", action="store_true",
                    help="skip (a), the writers' rows: only replay, import and export (b)")
    args = ap.parse_args(argv)
    args.levels = [int(x) for x in args.levels.split(",") if x.strip()]
    print(f"bench/logs.py — {machine()}, load average {os.getloadavg()[0]:.1f}")
    spec, frames, samples, rig = session(args.seconds, args.seed)
    if not args.no_record:
        print_record(args, bench_record(args, spec, frames, samples, rig))
    print_replay(args, bench_replay(args, spec, frames))
    return 0


def print_record(args, r: dict) -> None:
    h = 3600.0 / r["bus_s"]
    print(f"\n(a) recording: {r['frames']} frames + {r['decoded']} decoded samples in {r['bus_s']:.2f} s of bus time "
          f"({r['frames'] / r['bus_s']:.0f} frames/s, the session {r['k']:.2f}x compressed); {r['messages']} messages "
          f"written; CPU clock, best of {args.repeats}")
    rows = [("writer", "CPU share of one core", "file size per hour", "vs target")]
    from ammr.bridge.recorder import ZSTD_LEVEL

    rows.append((f"McapRecorder (ours: hand CDR, chunks built at close, zstd {ZSTD_LEVEL}, 0.25 s chunks)",
                 f"{100 * r['ours_cpu_s'] / r['bus_s']:.1f} %", f"{r['ours_bytes'] * h / 1e9:.3f} GB/h",
                 f"{'met' if r['ours_cpu_s'] / r['bus_s'] <= 0.15 else 'NOT met'} (<= 15 %), "
                 f"{'met' if r['ours_bytes'] * h / 1e9 <= 0.5 else 'NOT met'} (<= 0.5 GB/h)"))
    rows.append(("McapRecorder, can_layout=\"batch\" (one CanFrameBatch per bus, direction and chunk)",
                 f"{100 * r['batch_cpu_s'] / r['bus_s']:.1f} %", f"{r['batch_bytes'] * h / 1e9:.3f} GB/h",
                 f"{'met' if r['batch_cpu_s'] / r['bus_s'] <= 0.15 else 'NOT met'} (<= 15 %), "
                 f"{'met' if r['batch_bytes'] * h / 1e9 <= 0.5 else 'NOT met'} (<= 0.5 GB/h)"))
    for level, (cpu_s, nbytes) in r["levels"].items():
        rows.append((f"  the same at zstd level {level}", f"{100 * cpu_s / r['bus_s']:.1f} %",
                     f"{nbytes * h / 1e9:.3f} GB/h", ""))
    rows.append(("baseline: mcap Writer, one add_message per message (payload given)",
                 f"{100 * r['plain_cpu_s'] / r['bus_s']:.1f} %", f"{r['plain_bytes'] * h / 1e9:.3f} GB/h", ""))
    rows.append(("baseline: mcap_ros2 Writer, a dict per message",
                 f"{100 * r['ros2_cpu_s'] / r['bus_s']:.1f} %", f"{r['ros2_bytes'] * h / 1e9:.3f} GB/h", ""))
    print_table(rows)
    nf = r["frames"]
    print(f"    vs mcap's plain Writer: {r['ours_cpu_s'] / r['plain_cpu_s']:.2f}x its CPU time, "
          f"{r['ours_bytes'] / r['plain_bytes']:.2f}x its size")
    print(f"    where the bytes of ours go, per CAN frame ({r['messages'] / nf:.2f} messages per frame): compressed "
          f"chunks {r['chunk_bytes'] / nf:.1f} B (from {r['chunk_raw_bytes'] / nf:.1f} B of records), message "
          f"indexes {r['index_bytes'] / nf:.1f} B (16 B per message, uncompressed: "
          f"{r['index_bytes'] * h / 1e9:.3f} GB/h alone), the rest "
          f"{(r['ours_bytes'] - r['chunk_bytes'] - r['index_bytes']) / nf:.1f} B")
    print(f"    batch layout: {r['batch_cpu_s'] / r['plain_cpu_s']:.2f}x the plain Writer's CPU time, "
          f"{r['batch_bytes'] / r['plain_bytes']:.2f}x its size ({r['batch_bytes'] / r['ours_bytes']:.2f}x the frames "
          f"layout's); {r['batch_messages']} messages; per CAN frame: compressed chunks "
          f"{r['batch_chunk_bytes'] / nf:.1f} B (from {r['batch_chunk_raw_bytes'] / nf:.1f} B), message indexes "
          f"{r['batch_index_bytes'] / nf:.1f} B, the rest "
          f"{(r['batch_bytes'] - r['batch_chunk_bytes'] - r['batch_index_bytes']) / nf:.1f} B; the decoded topics "
          f"alone (no raw frames) {r['decoded_bytes'] * h / 1e9:.3f} GB/h, so the batched frames "
          f"{(r['batch_bytes'] - r['decoded_bytes']) / nf:.1f} B per frame")
    print(f"    the decoded topics at the session's own rate ({r['own_rate_decoded']} samples in the "
          f"{r['bus_s']:.2f} s, not {r['k']:.2f}x faster; size only, one run): frames layout "
          f"{r['own_rate_frames_bytes'] * h / 1e9:.3f} GB/h, batch layout "
          f"{r['own_rate_batch_bytes'] * h / 1e9:.3f} GB/h "
          f"({'met' if r['own_rate_batch_bytes'] * h / 1e9 <= 0.5 else 'NOT met'}: <= 0.5 GB/h); the decoded topics "
          f"alone {r['own_rate_decoded_bytes'] * h / 1e9:.3f} GB/h")


def print_replay(args, q: dict) -> None:
    print(f"\n(b) the session's {q['rx']} rx frames ({q['all']} in all), CPU clock, best of {args.repeats}")
    rows = [("", "frames/s", "vs the core alone")]
    rows.append(("baseline: BridgeCore.on_frame on frames in memory", f"{q['core_hz']:,.0f}", "1.00"))
    rows.append(("ammr log replay (read + parse + core + /odom check)", f"{q['replay_hz']:,.0f}",
                 f"{q['replay_hz'] / q['core_hz']:.2f} ({'met' if q['replay_hz'] >= 0.5 * q['core_hz'] else 'NOT met'}: "
                 ">= 0.50)"))
    rows.append((f"  per frame, without the fixed {q['replay_fixed_s'] * 1e3:.0f} ms (a fresh core, the file opened)",
                 f"{q['replay_marginal_hz']:,.0f}", f"{q['replay_marginal_hz'] / q['core_hz']:.2f}"))
    rows.append(("  reading the frames alone (iter_can_frames)", f"{q['read_hz']:,.0f}",
                 f"{q['read_hz'] / q['core_hz']:.2f}"))
    rows.append(("ammr log replay, can_layout=\"batch\" log of the same session", f"{q['replay_batch_hz']:,.0f}",
                 f"{q['replay_batch_hz'] / q['core_hz']:.2f}"))
    rows.append(("  reading the frames alone, batch layout", f"{q['read_batch_hz']:,.0f}",
                 f"{q['read_batch_hz'] / q['core_hz']:.2f}"))
    rows.append(("ammr log import (candump .log -> MCAP + derived topics)", f"{q['import_hz']:,.0f}",
                 f"{q['import_hz'] / q['core_hz']:.2f}"))
    rows.append(("ammr log import --can-layout batch", f"{q['import_batch_hz']:,.0f}",
                 f"{q['import_batch_hz'] / q['core_hz']:.2f}"))
    for fmt in ("log", "asc", "blf"):
        rows.append((f"ammr log export --to {fmt}", f"{q[f'export_{fmt}_hz']:,.0f}",
                     f"{q[f'export_{fmt}_hz'] / q['core_hz']:.2f}"))
    print_table(rows)


if __name__ == "__main__":
    raise SystemExit(main())
