"""The raw frames batched (``McapRecorder(can_layout="batch")``: one ammr_msgs/CanFrameBatch per
bus, direction and chunk): the same session recorded in both layouts at once (two recorders on
one lockstep rig) gives the same frames -- id, data, time to the ns, direction, bus -- through
every reader: mcap + mcap_ros2 (the public readers, with the schema in the file),
iter_can_frames, replay, export, decode, info, play's selection, repair, an unfinished file."""

from __future__ import annotations

import io
import shutil

import pytest

from ammr.bridge.log_convert import export_can_log, import_can_log, repair
from ammr.bridge.log_play import schedule, select_frames
from ammr.bridge.log_reader import (LogFile, can_topics, iter_can_frames, iter_decoded_lines, parse_can_batch,
                                    replay)
from ammr.bridge.recorder import CAN_BATCH_TYPE, McapRecorder
from ammr.bridge.ros2_schemas import SCHEMAS
from ammr.errors import InputError
from ammr.firmware_spec import default_spec
from ammr.protocol.frame import Frame
from ammr.tools.cli import main
from support_recording import T0_NS, cut_demo_short

SPEC = default_spec()


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """One lockstep session, recorded in both layouts by two recorders at once."""
    from ammr.hil_tests.rig import LockstepRig

    d = tmp_path_factory.mktemp("batch")
    rig = LockstepRig(seed=0)
    recs = {lay: McapRecorder(d / f"{lay}.mcap", rig.spec, t0_unix_ns=T0_NS, can_layout=lay)
            for lay in ("frames", "batch")}
    for rec in recs.values():
        rec.attach(rig.core)
    rig.on_frame_seen(lambda seen: [rec.tap(seen.sender, seen.frame) for rec in recs.values()])
    rig.start()
    rig.command(rig.core.set_joint_targets, (0.1, -1.2, 1.2, -1.57, -1.57, 0.2))
    for _ in range(10):
        rig.command(rig.core.set_twist, 0.4, 0.1, 0.5)
        rig.run_for(0.05)
    for rec in recs.values():
        rec.finish()
        assert rec.error is None, rec.error
    assert recs["batch"].can_frames == recs["frames"].can_frames == len(rig.frames) > 1000
    return {lay: rec.path for lay, rec in recs.items()}


def _key(r) -> tuple:
    return (r.log_time_ns, r.bus, r.direction, r.arbitration_id, r.data, r.is_extended, r.is_remote, r.is_error,
            r.dlc, r.t_s)


def _frames(path, topics=None) -> list[tuple]:
    with LogFile(path) as log:
        return [_key(r) for r in iter_can_frames(log, topics)]


def _canonical(frames: list[tuple]) -> list[tuple]:
    """Frames of one nanosecond on different topics have no order between them in the batch
    layout (each topic's own order is kept): compare in (time, bus, direction) order, stable."""
    return sorted(frames, key=lambda f: (f[0], f[1], f[2]))


def test_the_batch_layout_has_batch_topics_and_its_schema_only(both):
    with LogFile(both["batch"]) as log:
        topics = log.topics()
        assert {t for t in topics if t.startswith("/can/")} == {"/can/can0/rx/batch", "/can/can0/tx/batch"}
        assert all(topics[t].schema == CAN_BATCH_TYPE for t in can_topics(log))
        assert can_topics(log, "rx") == ["/can/can0/rx/batch"]
        assert log.metadata["ammr.recording"]["can_layout"] == "batch"
        names = {s.name for s in log.summary.schemas.values()}
        assert CAN_BATCH_TYPE in names and "can_msgs/msg/Frame" not in names
        # decoded topics: the same counts in both layouts
    with LogFile(both["frames"]) as log2:
        other = log2.topics()
        assert "ammr_msgs/msg/CanFrameBatch" not in {s.name for s in log2.summary.schemas.values()}
    for t, ti in other.items():
        if not t.startswith("/can/"):
            assert topics[t].count == ti.count, t


def test_public_readers_decode_the_batches_with_the_schema_in_the_file(both):
    """mcap's reader + mcap_ros2's decoder, nothing of ours: the batches give every frame the
    per-frame layout holds (per topic, in order), times exact to the ns."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    got: dict[str, list] = {}
    with open(both["batch"], "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for sch, ch, msg, d in r.iter_decoded_messages(topics=["/can/can0/rx/batch", "/can/can0/tx/batch"]):
            assert sch.name == CAN_BATCH_TYPE and sch.encoding == "ros2msg" and sch.data.decode() == SCHEMAS[sch.name]
            stamp = d.header.stamp.sec * 1_000_000_000 + d.header.stamp.nanosec
            assert stamp == msg.log_time and d.dt_ns[0] == 0
            n = len(d.id)
            assert len(d.dt_ns) == len(d.dlc) == len(d.is_rtr) == len(d.is_extended) == len(d.is_error) == n > 0
            assert len(d.data) == 8 * n
            t = stamp
            data = bytes(d.data)
            for i in range(n):
                t += d.dt_ns[i]
                got.setdefault(ch.topic.removesuffix("/batch"), []).append(
                    (t, d.header.frame_id, d.id[i], data[8 * i: 8 * i + d.dlc[i]], d.is_extended[i]))
    want: dict[str, list] = {}
    with open(both["frames"], "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, ch, msg, d in r.iter_decoded_messages(topics=["/can/can0/rx", "/can/can0/tx"], log_time_order=False):
            want.setdefault(ch.topic, []).append((msg.log_time, d.header.frame_id, d.id, bytes(d.data)[: d.dlc],
                                                  d.is_extended))
    assert got == want and len(want["/can/can0/rx"]) > 500 and len(want["/can/can0/tx"]) > 100


def test_iter_can_frames_gives_the_same_frames_from_both_layouts(both):
    frames, batch = _frames(both["frames"]), _frames(both["batch"])
    assert len(batch) == len(frames)
    assert _canonical(batch) == _canonical(frames)
    assert [f[0] for f in batch] == sorted(f[0] for f in batch)            # log-time order
    rx = _frames(both["batch"], ["/can/can0/rx/batch"])
    assert rx == _frames(both["frames"], ["/can/can0/rx"]) and rx         # one topic: the very same order
    assert _frames(both["batch"], ["/can/can0/tx/batch"]) == _frames(both["frames"], ["/can/can0/tx"])


def test_replay_is_stamp_for_stamp_the_same(both):
    res = {}
    for lay, path in both.items():
        with LogFile(path) as log:
            res[lay] = replay(log, SPEC)
    a, b = res["frames"], res["batch"]
    assert b.frames == a.frames > 500 and b.odometry == a.odometry and b.rx == a.rx
    assert (b.recorded, b.compared, b.unmatched, b.max_position_error_m) == (a.recorded, a.compared, 0, 0.0)
    assert b.compared == b.recorded > 0 and (b.joints, b.imu, b.dose) == (a.joints, a.imu, a.dose)
    assert [(e.kind, e.t_s) for e in b.events] == [(e.kind, e.t_s) for e in a.events]


@pytest.mark.parametrize("fmt", ["log", "asc"])
def test_export_writes_the_same_capture_from_both_layouts(both, tmp_path, fmt):
    out = {}
    for lay, path in both.items():
        p, n = export_can_log(path, fmt, tmp_path / f"{lay}.{fmt}")
        out[lay] = (n, sorted(p.read_text().splitlines()[3 if fmt == "asc" else 0:]))
    assert out["batch"] == out["frames"] and out["batch"][0] > 1000
    p, n = export_can_log(both["batch"], "log", tmp_path / "rx.log", directions=("rx",))
    assert n == len(_frames(both["frames"], ["/can/can0/rx"]))


def test_decode_prints_one_line_per_frame_in_time_order(both):
    lines = {}
    for lay, path in both.items():
        with LogFile(path) as log:
            # the frames among /odom and /events (the other topics decode alike in both layouts)
            topics = [*can_topics(log), "/odom", "/events"]
            lines[lay] = [ln.replace("/batch  ", "  ") for ln in iter_decoded_lines(log, SPEC, topics)]
    a, b = lines["frames"], lines["batch"]
    assert len(b) == len(a) and sorted(b) == sorted(a)
    # per topic, the same lines in the same order (the E2E judged in order, as a listener would)
    for topic in ("/can/can0/rx", "/can/can0/tx", "/odom"):
        assert [ln for ln in b if f"  {topic}  " in ln] == [ln for ln in a if f"  {topic}  " in ln]
    ts = [float(ln.split()[0]) for ln in b]
    assert ts == sorted(ts)


def test_info_counts_the_batched_frames(both, capsys):
    n_rx = len(_frames(both["frames"], ["/can/can0/rx"]))
    assert main(["log", "info", str(both["batch"])]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "/can/can0/rx/batch" in ln)
    assert f"({n_rx} frames, " in line and "ammr_msgs/msg/CanFrameBatch [ros2msg]" in line
    assert main(["log", "replay", str(both["batch"])]) == 0
    assert "-> MATCH" in capsys.readouterr().out


def test_play_selects_and_schedules_the_same_frames(both):
    plans = {}
    for lay, path in both.items():
        with LogFile(path) as log:
            sel = select_frames(iter_can_frames(log), SPEC, start_s=0.2, end_s=0.5, boards=["wheel"],
                                directions=("rx",))
        plans[lay] = [(off, _key(fr)) for off, fr in schedule(sel, 2.0)]
    assert plans["batch"] == plans["frames"] and plans["batch"]


def test_repair_and_an_unfinished_file_keep_the_batches(both, tmp_path):
    full = _frames(both["batch"])
    res = repair(both["batch"], tmp_path / "copy.mcap")
    assert res.was_finished and _frames(res.out) == full
    # cut short (a crash): read linearly as far as it goes, then repaired
    data = both["batch"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with LogFile(cut) as log:
        assert not log.finished
        got = [_key(r) for r in iter_can_frames(log)]
    assert 0 < len(got) < len(full)
    assert set(got) <= set(full)
    fixed = repair(cut, tmp_path / "fixed.mcap")
    assert not fixed.was_finished and _canonical(_frames(fixed.out)) == _canonical(got)


def _synthetic(rec: McapRecorder) -> list[tuple]:
    """Frames of two buses, both directions, every dlc, standard and extended ids, a step back
    in time, equal times, and a gap longer than a uint32 of ns."""
    out = []
    t = 0.0
    for i in range(400):
        t += 0.0001 * (1 + i % 3)
        if i == 200:
            t -= 0.0005                        # the time steps back
        if i == 300:
            t += 5.0                           # > 2**32 ns after the frame before
        bus = "can0" if i % 5 else "can1"
        fid = 0x1ABCDEF0 + i if i % 7 == 0 else 0x100 + i % 50
        data = bytes((i + k) & 0xFF for k in range(i % 9))
        direction = "tx" if i % 4 == 0 else "rx"
        rec.record_frame(t, Frame(fid, data, t, bus), direction)
        if i == 50:
            rec.record_frame(t, Frame(0x7FF, b"\x01", t, bus), direction)   # same ns, same topic
        out.append((t, bus, direction, fid, data))
    return out


def test_synthetic_frames_come_back_exactly_from_both_layouts(tmp_path):
    got = {}
    for lay in ("frames", "batch"):
        path = tmp_path / f"{lay}.mcap"
        with McapRecorder(path, t0_unix_ns=T0_NS, can_layout=lay, chunk_duration_s=None) as rec:
            _synthetic(rec)
        got[lay] = _frames(path)
    assert _canonical(got["batch"]) == _canonical(got["frames"]) and len(got["batch"]) == 401
    assert {f[1] for f in got["batch"]} == {"can0", "can1"}
    assert any(f[5] for f in got["batch"]) and {f[8] for f in got["batch"]} == set(range(9))
    with LogFile(tmp_path / "batch.mcap") as log:
        assert sorted(can_topics(log)) == ["/can/can0/rx/batch", "/can/can0/tx/batch", "/can/can1/rx/batch",
                                           "/can/can1/tx/batch"]


def test_a_batch_closes_with_its_chunk_so_a_crash_loses_at_most_the_chunk(tmp_path):
    """9,000 frames/s for 2 s without finishing: what is on disk (read as a crashed file) holds
    every frame but the last chunk's 0.25 s; every batch lies inside one chunk."""
    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, t0_unix_ns=T0_NS, can_layout="batch")
    n = 18_000
    for i in range(n):
        t = i / 9000
        rec.record_frame(t, Frame(0x101 + i % 20, b"\x00\x01\x02\x03", t, "can0"), "rx")
    with LogFile(path) as log:
        assert not log.finished
        got = list(iter_can_frames(log))
    assert got and got[-1].t_s >= (n - 1) / 9000 - 0.25 - 1e-3
    assert [r.log_time_ns for r in got] == [T0_NS + round(i / 9000 * 1e9) for i in range(len(got))]
    rec.finish()
    with LogFile(path) as log:
        for ci in log.summary.chunk_indexes:
            assert ci.message_end_time - ci.message_start_time <= 0.26e9
        spans = []
        for _, ch, msg, _ in log.messages(["/can/can0/rx/batch"], decode=False):
            stamp, _, times, *_ = parse_can_batch(msg.data)
            assert stamp == msg.log_time == int(times[0])
            spans.append((int(times[0]), int(times[-1])))
        assert all(b - a <= 0.25e9 for a, b in spans) and len(spans) >= 8
        assert sum(1 for _ in iter_can_frames(log)) == n


def test_bad_layout_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="can_layout = 'rows'") as ei:
        McapRecorder(io.BytesIO(), can_layout="rows")
    assert ei.value.field == "can_layout"
    with pytest.raises(InputError, match="can_layout"):
        import_can_log(tmp_path / "x.log", can_layout="rows")
    with pytest.raises(ValueError):
        parse_can_batch(b"\x00\x01\x00\x00" + bytes(60))


def test_import_and_demo_take_can_layout_batch(both, tmp_path, capsys, monkeypatch):
    cap, n = export_can_log(both["frames"], "log", tmp_path / "cap.log")
    assert main(["log", "import", str(cap), "-o", str(tmp_path / "imp.mcap"), "--can-layout", "batch"]) == 0
    capsys.readouterr()
    with LogFile(tmp_path / "imp.mcap") as log:
        assert all(t.endswith("/batch") for t in can_topics(log)) and sum(1 for _ in iter_can_frames(log)) == n
        assert replay(log, SPEC).frames > 0
    cut_demo_short(monkeypatch, 6)
    path = tmp_path / "demo.mcap"
    assert main(["demo", "--lockstep", "--quiet", "--record", str(path), "--can-layout", "batch"]) == 0
    out = capsys.readouterr().out
    assert "raw CAN frames, batched" in out
    with LogFile(path) as log:
        assert can_topics(log) == ["/can/can0/rx/batch", "/can/can0/tx/batch"]
        res = replay(log, SPEC)
        assert res.compared == res.recorded > 0 and res.max_position_error_m == 0.0
    shutil.rmtree(tmp_path, ignore_errors=True)



@pytest.mark.usefixtures("no_leaks", "no_can_environment")
def test_ammr_bridge_records_batches_with_can_layout_batch(tmp_path, capsys):
    import random

    path = tmp_path / "bridge.mcap"
    assert main(["bridge", "--interface", "virtual", "--channel", f"batch-{random.randrange(1 << 30)}", "--record",
                 str(path), "--can-layout", "batch", "--duration", "0.3", "--status", "off"]) == 0
    err = capsys.readouterr().err
    assert "raw CAN frames, batched)" in err
    with LogFile(path) as log:
        assert can_topics(log) == ["/can/can0/rx/batch", "/can/can0/tx/batch"]
        assert log.metadata["ammr.recording"]["can_layout"] == "batch" and "ammr.bridge" in log.metadata
        assert any(r.direction == "tx" for r in iter_can_frames(log))


@pytest.mark.parametrize("bus", ["can0", "c", "bus-seven"])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_the_batch_encoder_is_byte_for_byte_mcap_ros2s(bus, n):
    from mcap_ros2._dynamic import serialize_dynamic

    from ammr.bridge.recorder import encode_can_batch

    times = [T0_NS + 1000 * i * i for i in range(n)]
    ids = [0x100 + i if i % 2 else 0x1ABCDE00 + i for i in range(n)]
    datas = [bytes(range(i, i + (3 * i) % 9)) for i in range(n)]
    enc = serialize_dynamic(CAN_BATCH_TYPE, SCHEMAS[CAN_BATCH_TYPE])[CAN_BATCH_TYPE]
    sec, nsec = divmod(times[0], 1_000_000_000)
    want = enc({"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": bus},
                "dt_ns": [0] + [b - a for a, b in zip(times, times[1:])], "id": ids, "dlc": [len(d) for d in datas],
                "data": b"".join(d.ljust(8, b"\0") for d in datas), "is_rtr": [False] * n,
                "is_extended": [i > 0x7FF for i in ids], "is_error": [False] * n})
    got = encode_can_batch(bus.encode(), times, ids, datas)
    assert got == want
    stamp, name, t, fid, dlc, data, rtr, ext, err = parse_can_batch(got)
    assert (stamp, name, t.tolist(), fid.tolist(), dlc.tolist()) == (times[0], bus, times, ids, [len(d) for d in datas])
    assert [bytes(row[:k]) for row, k in zip(data, dlc)] == datas and ext.tolist() == [i > 0x7FF for i in ids]
