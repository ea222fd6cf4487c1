"""CAN captures of other tools in and out: ``ammr log import`` reads what python-can reads
(candump -L .log, .asc, .blf, .trc, .csv) into the project's MCAP layout with the topics a fresh
bridge core derives; ``ammr log export --to log|asc|blf`` writes the raw frames back out. Checked
with python-can's own writers and readers, and with a capture in candump -L's text format."""

from __future__ import annotations

import math
import re

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.bridge.log_convert import export_can_log, import_can_log
from ammr.bridge.log_reader import LogFile, iter_can_frames, parse_can_frame, replay
from ammr.errors import InputError
from support_recording import record_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return record_session(tmp_path_factory.mktemp("ie") / "session.mcap", drive_s=1.0)


@pytest.fixture(scope="module")
def original(session):
    with LogFile(session.path) as log:
        frames = list(iter_can_frames(log))
        res = replay(log)
        odom = _odom(log)
    return frames, res, odom


def _odom(log) -> list[tuple[int, float, float]]:
    return [(m.log_time, d.pose.pose.position.x, d.pose.pose.position.y) for _, _, m, d in log.messages(["/odom"])]


def _key(fr, t0_ns: int):
    return (fr.bus, fr.direction, fr.arbitration_id, fr.data, fr.log_time_ns - t0_ns)


# -- the hand-written can_msgs/Frame parser ------------------------------------------------------
@settings(max_examples=60)
@given(channel=st.text(st.characters(min_codepoint=48, max_codepoint=122), min_size=1, max_size=11),
       fid=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=8), sec=st.integers(0, 2**31 - 1),
       nsec=st.integers(0, 999_999_999), flags=st.tuples(st.booleans(), st.booleans(), st.booleans()))
def test_parse_can_frame_agrees_with_mcap_ros2s_encoder(channel, fid, data, sec, nsec, flags):
    from mcap_ros2._dynamic import serialize_dynamic

    from ammr.bridge.ros2_schemas import SCHEMAS

    enc = serialize_dynamic("can_msgs/msg/Frame", SCHEMAS["can_msgs/msg/Frame"])["can_msgs/msg/Frame"]
    rtr, ext, err = flags
    payload = enc({"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": channel}, "id": fid,
                   "is_rtr": rtr, "is_extended": ext, "is_error": err, "dlc": len(data),
                   "data": list(data.ljust(8, b"\0"))})
    assert parse_can_frame(payload) == (channel, fid, rtr, ext, err, len(data), data)


# -- export: python-can reads what we write ------------------------------------------------------
@pytest.mark.parametrize("fmt", ["log", "asc", "blf"])
def test_export_writes_every_frame_that_python_can_reads_back(session, original, tmp_path, fmt):
    frames, _, _ = original
    out, n = export_can_log(session.path, fmt, tmp_path / f"x.{fmt}")
    assert n == len(frames)
    kw = {"relative_timestamp": False} if fmt == "asc" else {}
    back = list(can.LogReader(out, **kw))
    assert len(back) == n
    t_first = frames[0].log_time_ns / 1e9
    for fr, m in zip(frames, back):
        assert (m.arbitration_id, bytes(m.data), m.is_rx) == (fr.arbitration_id, fr.data, fr.direction == "rx")
        assert m.channel == ("can0" if fmt == "log" else 0)
        if fmt == "asc":   # relative to the header's date, which keeps milliseconds
            assert abs((m.timestamp - back[0].timestamp) - (fr.log_time_ns / 1e9 - t_first)) < 2e-6
        else:
            assert abs(m.timestamp - fr.log_time_ns / 1e9) < 2e-6


@pytest.mark.parametrize("fmt", ["log", "asc", "blf"])
def test_export_then_import_gives_back_the_frames_and_the_derived_topics(session, original, tmp_path, fmt):
    frames, res, odom = original
    out, _ = export_can_log(session.path, fmt, tmp_path / f"rt.{fmt}")
    imp = import_can_log(out, tmp_path / f"rt-{fmt}.mcap")
    assert imp.frames == len(frames) and imp.skipped == 0 and imp.channels[("can0" if fmt == "log" else "0")] == "can0"
    with LogFile(imp.out) as log:
        got = list(iter_can_frames(log))
        odom2 = _odom(log)
        assert log.metadata["ammr.import"]["format"] == fmt
        assert log.metadata["ammr.bridge"]["odometry_method"] == "exact"
    t0a, t0b = frames[0].log_time_ns, got[0].log_time_ns
    assert [k[:4] for k in map(lambda f: _key(f, t0a), frames)] == [k[:4] for k in map(lambda f: _key(f, t0b), got)]
    assert max(abs(_key(a, t0a)[4] - _key(b, t0b)[4]) for a, b in zip(frames, got)) <= 2_000   # ns
    # The derived odometry is the bridge's on the same frames (times within 2 us of the original).
    assert len(odom2) == len(odom) == len(res.odometry)
    assert max(math.hypot(a[1] - b[1], a[2] - b[2]) for a, b in zip(odom, odom2)) < 1e-6


# -- import: files written by python-can's own writers ------------------------------------------
@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".trc", ".csv"])
def test_import_reads_every_format_python_can_writes(session, original, tmp_path, suffix):
    frames, res, odom = original
    path = tmp_path / f"capture{suffix}"
    with can.Logger(path) as w:
        for fr in frames:
            w.on_message_received(can.Message(timestamp=fr.log_time_ns / 1e9, arbitration_id=fr.arbitration_id,
                                              is_extended_id=fr.is_extended, data=fr.data,
                                              is_rx=fr.direction == "rx", channel=0 if suffix != ".log" else "vcan0"))
    imp = import_can_log(path)
    assert imp.out == path.with_suffix(".mcap")
    assert imp.frames == len(frames) and (imp.rx, imp.tx) == (res.frames, len(frames) - res.frames)
    with LogFile(imp.out) as log:
        got = list(iter_can_frames(log))
        odom2 = _odom(log)
    assert {f.bus for f in got} == {"can0"}
    assert [(f.direction, f.arbitration_id, f.data) for f in got] == [(f.direction, f.arbitration_id, f.data)
                                                                        for f in frames]
    assert len(odom2) == len(odom)
    # TRC keeps 0.1 ms, CSV and the others microseconds: the paths agree to well under 0.1 mm.
    assert max(math.hypot(a[1] - b[1], a[2] - b[2]) for a, b in zip(odom, odom2)) < 1e-4


# -- a capture in candump -L's own format ----------------------------------------------------------
def candump_l(frames, iface: str = "vcan0") -> str:
    """What ``candump -L vcan0`` prints: ``(sec.usec) iface ID#HEX`` (3 hex digits for a base ID,
    upper case, no direction flag)."""
    return "".join(f"({fr.log_time_ns // 1000 // 1_000_000}.{fr.log_time_ns // 1000 % 1_000_000:06d}) {iface} "
                   f"{fr.arbitration_id:03X}#{fr.data.hex().upper()}\n" for fr in frames)


def test_a_candump_capture_imports_replays_and_exports(session, original, tmp_path, capsys):
    from ammr.tools.cli import main

    frames, res, odom = original
    text = candump_l(frames)
    assert text.splitlines()[0].startswith("(1700000000.") and " vcan0 " in text.splitlines()[0]
    cap = tmp_path / "candump-2026-12-17_071500.log"
    cap.write_text(text)
    assert main(["log", "import", str(cap), "-o", str(tmp_path / "cap.mcap")]) == 0
    out = capsys.readouterr().out
    assert f"{len(frames)} frames ({res.frames} rx" in out and "vcan0 -> can0" in out and "/odom" in out
    assert main(["log", "replay", str(tmp_path / "cap.mcap")]) == 0      # its own derived /odom, stamp for stamp
    assert "MATCH" in capsys.readouterr().out
    with LogFile(tmp_path / "cap.mcap") as log:
        assert len(_odom(log)) == len(odom)
    assert main(["log", "export", str(tmp_path / "cap.mcap"), "--to", "log", "-o", str(tmp_path / "back.log"),
                 "--direction", "rx"]) == 0
    back = list(can.LogReader(tmp_path / "back.log"))
    assert len(back) == res.frames and all(m.is_rx for m in back)


def test_a_literal_candump_capture(tmp_path):
    # Three lines as candump -L prints them on the robot: the wheel board's heartbeat, encoders
    # and an unknown ID; -L has no direction, the spec decides (the host's own IDs would be tx).
    from ammr.firmware_spec import default_spec

    spec = default_spec()
    hb = spec.frame("Heartbeat_Wheel").frame_id
    cap = tmp_path / "three.log"
    cap.write_text(f"(1797491000.000100) can0 {hb:03X}#0100000000000000\n"
                   f"(1797491000.010100) can0 {hb:03X}#0100000000000000\n"
                   "(1797491000.020000) can0 7F0#DEADBEEF\n")
    imp = import_can_log(cap)
    with LogFile(imp.out) as log:
        got = list(iter_can_frames(log))
    assert [(f.arbitration_id, f.data, f.direction, f.bus) for f in got] == [
        (hb, bytes.fromhex("0100000000000000"), "rx", "can0"), (hb, bytes.fromhex("0100000000000000"), "rx", "can0"),
        (0x7F0, bytes.fromhex("DEADBEEF"), "rx", "can0")]
    assert imp.t0_unix_ns == 1797491000_000100_000 and [f.log_time_ns for f in got] == [
        1797491000_000100_000, 1797491000_010100_000, 1797491000_020000_000]


def test_bad_captures_and_options_are_clear_errors(session, tmp_path):
    with pytest.raises(InputError, match="no such file"):
        import_can_log(tmp_path / "none.log")
    (tmp_path / "x.pcap").write_bytes(b"")
    with pytest.raises(InputError, match="unknown capture format '.pcap'"):
        import_can_log(tmp_path / "x.pcap")
    (tmp_path / "empty.log").write_text("")
    with pytest.raises(InputError, match="no CAN data frames"):
        import_can_log(tmp_path / "empty.log")
    (tmp_path / "bad.log").write_text("(1.0) can0 123#00\nthis is not candump\n")
    with pytest.raises(InputError, match="could not read it after 1 frames"):
        import_can_log(tmp_path / "bad.log")
    assert not (tmp_path / "bad.mcap").exists()
    (tmp_path / "two.log").write_text("(1797491000.0) can0 123#00\n(1797491000.1) can7 123#00\n")
    with pytest.raises(InputError, match="'can7' has no bus left"):
        import_can_log(tmp_path / "two.log")
    with pytest.raises(InputError, match="not a bus of the spec"):
        import_can_log(tmp_path / "two.log", channel_map={"can7": "can9"})
    with pytest.raises(InputError, match="must be one of log, asc, blf"):
        export_can_log(session.path, "trc")
    with pytest.raises(InputError, match="must end in .asc"):
        export_can_log(session.path, "asc", tmp_path / "x.log")


def _candump_mix(seed: int, n: int) -> str:
    """A seeded mix of every line shape candump -L and python-can's writer produce, and of the
    spellings python-can reads alike: times with 0-9 decimals (at and past 2**53 as digits), odd
    spacing, CRLF, blank lines, flags, channel names of several lengths, FD, remote, error frames,
    odd digit counts, short IDs; the last line may lack its newline."""
    import random

    rng = random.Random(seed)
    lines = []
    for i in range(n):
        sec = rng.choice([1797491000 + i // 100, i // 50, 0])
        digits = rng.choice([6, 6, 6, 0, 1, 3, 9])
        frac = f"{rng.randrange(10**digits):0{digits}d}" if digits else ""
        t = rng.choice([f"({sec}.{frac})", f"({sec}.{frac})", f"({sec}.{frac})", f"({sec})", f"({sec}.)"])
        ch = rng.choice(["vcan0", "can1", "0", "3", "can10", "vcan0", "x"])
        kind = rng.randrange(10)
        k = rng.randrange(9)
        data = bytes(rng.randrange(256) for _ in range(k)).hex()
        data = data.upper() if rng.random() < 0.3 else data
        if kind < 4:
            frame = f"{rng.randrange(0x800):03X}#{data}"
        elif kind == 4:
            frame = f"{rng.randrange(0x20000000):08X}#{data}"
        elif kind == 5:
            frame = f"{rng.randrange(0x800):03X}#R" + rng.choice(["", str(rng.randrange(9))])
        elif kind == 6:
            frame = f"{rng.randrange(0x800):03X}##{rng.randrange(4)}" + bytes(rng.randrange(256) for _ in
                                                                           range(rng.choice([8, 12, 64]))).hex()
        elif kind == 7:
            frame = f"{0x20000000 | rng.choice([0x80, 0x04, 0x80 | 0x10]):08X}#{'00' * 8}"   # error frames
        elif kind == 8:
            frame = f"{rng.randrange(0x800):03X}#{data}{rng.choice(['', 'A'])}"            # odd digits too
        else:
            frame = f"{rng.randrange(0x800):X}#{data}"                                    # short ID
        tail = rng.choice(["", "", "", " R", " T", " r", " t"])
        sep = rng.choice([" "] * 12 + ["  ", "\t"])
        end = rng.choice(["\n"] * 20 + ["\r\n", " \n", "\n\n"])
        lead = " " if rng.random() < 0.01 else ""
        lines.append(f"{lead}{t}{sep}{ch} {frame}{tail}{end}")
    text = "".join(lines)
    return text.rstrip("\n") if seed % 2 else text


@pytest.mark.parametrize("seed", [5, 6, 7, 8])
def test_the_candump_fast_path_reads_what_python_cans_reader_reads(tmp_path, seed):
    # The plain lines are split in blocks with numpy (speed), every other one goes to python-can's
    # reader in its place: a seeded mix of every line shape must give the same frames (time,
    # channel, ID, data or skipped, direction), in order, either way -- with blocks of the file
    # small enough that lines and shapes straddle them, and with one block.
    from ammr.bridge.log_convert import _candump_records, _python_can_records

    cap = tmp_path / "mix.log"
    cap.write_text(_candump_mix(seed, 3000))
    with can.LogReader(cap) as reader:
        want = list(_python_can_records(reader))
    assert len(want) == 3000
    for block_bytes in (1 << 22, 4096, 777):
        got = list(_candump_records(cap, block_bytes))
        assert got == want, block_bytes
    assert sum(1 for r in want if r[3] is None) > 300      # and the shapes the import skips were there
    assert sum(1 for r in want if not r[4]) > 300
    # times whose digits make an integer past 2**53 (not exact as a double: float() on the text)
    assert len(re.findall(r"\(\d{10}\.\d{9}\)", cap.read_text())) > 50


def test_a_capture_python_can_cannot_read_fails_after_the_frames_before_the_bad_line(tmp_path):
    # a block's records before the line python-can cannot read are imported (counted) first
    cap = tmp_path / "late.log"
    cap.write_text("".join(f"(1797491000.{k:06d}) can0 123#00\n" for k in range(50)) + "not candump\n"
                   + "(1797491001.0) can0 123#00\n")
    with pytest.raises(InputError, match="could not read it after 50 frames"):
        import_can_log(cap)


def _file_messages(path) -> list:
    """Every message of an MCAP file in file order: (topic, log time, publish time, sequence, data)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.mark.parametrize("layout", ["frames", "batch"])
@pytest.mark.parametrize("direction", ["spec", "file"])
def test_the_import_records_what_a_frame_by_frame_import_records(original, tmp_path, monkeypatch, layout, direction):
    # The import parses, converts and records in blocks; a frame-by-frame import -- python-can's
    # reader, McapRecorder.record_frame and BridgeCore.on_frame per frame, as the import did
    # before -- must give the same messages on every topic (raw frames, every derived topic), in
    # the same order in the file, on a seeded capture of two channels (one mapped) with skipped lines
    # (error, remote, FD frames) among the frames and blocks of the file small enough to split it.
    import random

    from ammr.bridge import log_convert
    from ammr.bridge.core import BridgeCore
    from ammr.bridge.log_convert import _python_can_records
    from ammr.bridge.recorder import McapRecorder
    from ammr.firmware_spec import default_spec
    from ammr.protocol.frame import Frame

    frames, _, _ = original
    rng = random.Random(11)
    lines = []
    for fr in frames:
        us = fr.log_time_ns // 1000
        t = f"({us // 1_000_000}.{us % 1_000_000:06d})"
        flag = " R" if fr.direction == "rx" else " T"
        lines.append(f"{t} {'vcan1' if rng.random() < 0.1 else 'vcan0'} {fr.arbitration_id:03X}#{fr.data.hex()}{flag}\n")
        if rng.random() < 0.03:
            lines.append(rng.choice([f"{t} vcan0 20000080#0000000000000000\n", f"{t} vcan0 123#R\n",
                                     f"{t} vcan1 123##1{'00' * 12}\n"]))
    cap = tmp_path / "two.log"
    cap.write_text("".join(lines))
    monkeypatch.setattr(log_convert, "CANDUMP_BLOCK_BYTES", 8192)
    out = tmp_path / "x.mcap"       # (both files at the same path: the recorder's status names it)
    res = import_can_log(cap, out, can_layout=layout, direction=direction,
                         channel_map={"vcan0": "can0", "vcan1": "can0"})    # (the spec has one bus)
    assert res.channels == {"vcan0": "can0", "vcan1": "can0"} and res.skipped > 10
    got = _file_messages(out)
    out.unlink()

    spec = default_spec()
    host_tx = {f.frame_id for f in spec.frames.values() if f.sender == "host"}
    rec = McapRecorder(out, spec, t0_unix_ns=res.t0_unix_ns, can_layout=layout,
                       metadata={"imported_from": str(cap), "import_format": "log", "time": "t_s = capture time - "
                                 "the first frame's; log_time = t0_unix_ns + round(t_s * 1e9)"})
    core = BridgeCore(spec)
    rec.attach(core)
    n = skipped = 0
    with can.LogReader(cap) as reader:
        for ts, ch, fid, data, is_rx in _python_can_records(reader):
            if data is None:
                skipped += 1
                continue
            t_s = (round(ts * 1e6) * 1000 - res.t0_unix_ns) / 1e9
            frame = Frame(fid, data, t_s, res.channels[ch])
            d = ("tx" if fid in host_tx else "rx") if direction == "spec" else ("rx" if is_rx else "tx")
            rec.record_frame(t_s, frame, d)
            if d == "rx":
                core.on_frame(frame)
            n += 1
    rec.finish()
    assert (res.frames, res.skipped) == (n, skipped)
    want = _file_messages(out)
    diff = [(a, b) for a, b in zip(got, want) if a != b]
    assert len(got) == len(want) and not diff, diff[:1]
    assert {m[0] for m in got} >= {"/odom", "/tf", "/joint_states", "/imu", "/diagnostics"}


def test_a_capture_of_another_format_fails_after_the_frames_before_the_bad_line(tmp_path):
    # python-can's other readers are read in blocks too: the frames before the line its reader
    # cannot read are counted, as one by one
    path = tmp_path / "late.csv"
    with can.Logger(path) as w:
        for k in range(30):
            w.on_message_received(can.Message(timestamp=1797491000 + k * 0.01, arbitration_id=0x123, data=b"\x01",
                                              is_extended_id=False))
    path.write_text(path.read_text() + "not,a,frame\n" + path.read_text().splitlines()[-1] + "\n")
    with pytest.raises(InputError, match="could not read it after 30 frames"):
        import_can_log(path)
    assert not path.with_suffix(".mcap").exists()
