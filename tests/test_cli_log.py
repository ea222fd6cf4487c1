"""`ammr log info/decode/replay/plot` on a recorded lockstep session, on logs that are damaged or
not ours, and the errors for bad input."""

from __future__ import annotations

import json
import math

import pytest

from ammr.bridge.log_reader import LogFile, replay, to_dict
from ammr.bridge.recorder import McapRecorder
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame
from ammr.tools import log_cmd
from ammr.tools.cli import main
from support_recording import T0_NS, cut_demo_short, record_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return record_session(tmp_path_factory.mktemp("cli") / "session.mcap", chunk_size=32 * 1024)


def run(capsys, *argv):
    rc = main(["log", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


# -- info ------------------------------------------------------------------------------------
def test_info_lists_topics_counts_schemas_span_and_metadata(session, capsys):
    rc, out, _ = run(capsys, "info", session.path)
    assert rc == 0
    assert "profile:     ros2" in out
    assert f"messages:    {sum(session.counts.values())}" in out
    for topic, n in session.counts.items():
        line = next(ln for ln in out.splitlines() if ln.strip().startswith(topic + " "))
        assert f" {n} msgs" in line
    assert "can_msgs/msg/Frame [ros2msg]" in out and "ammr_msgs/msg/DoseRate [ros2msg]" in out
    assert "2023-11-14T22:13:20" in out          # T0_NS as a UTC date
    assert f"t0_unix_ns: {T0_NS}" in out and "odometry_method: exact" in out


# -- decode ----------------------------------------------------------------------------------
def test_decode_prints_typed_can_messages_and_topic_dicts_one_per_line(session, capsys):
    rc, out, _ = run(capsys, "decode", session.path, "--topic", "/can/can0/rx", "--limit", "40")
    lines = out.splitlines()
    assert rc == 0 and len(lines) == 40
    assert all(" /can/can0/rx  0x" in ln and "rejected" not in ln for ln in lines)
    assert any("Heartbeat(node=1, node_state=" in ln for ln in lines)
    rc, out, _ = run(capsys, "decode", session.path, "--topic", "/odom", "--topic", "/dose_rate")
    lines = out.splitlines()
    assert len(lines) == session.counts["/odom"] + session.counts["/dose_rate"]
    odom = [json.loads(ln.split("  /odom  ", 1)[1]) for ln in lines if "  /odom  " in ln]
    last = session.odometry[-1]
    assert odom[-1]["pose"]["pose"]["position"]["x"] == last.pose.x_m
    assert odom[-1]["child_frame_id"] == "base_link"
    t_printed = float(lines[0].split()[0])
    assert abs(t_printed - session.odometry[0].time_s) < 1e-6
    rc, out, _ = run(capsys, "decode", session.path)
    assert len(out.splitlines()) == sum(session.counts.values())


def test_decode_cuts_long_strings_short_unless_full(session, capsys):
    # /robot_description is the whole URDF: one line of ~10 kB unless asked for
    from ammr.bridge.log_reader import MAX_STRING

    rc, out, _ = run(capsys, "decode", session.path, "--topic", "/robot_description")
    (line,) = out.splitlines()
    data = json.loads(line.split("  /robot_description  ", 1)[1])["data"]
    assert rc == 0 and data.startswith("<?xml") and data.endswith(" chars in all)") and len(data) < MAX_STRING + 40
    n = int(data.rsplit("(", 1)[1].split()[0])
    rc, out, _ = run(capsys, "decode", session.path, "--topic", "/robot_description", "--full")
    full = json.loads(out.splitlines()[0].split("  /robot_description  ", 1)[1])["data"]
    assert len(full) == n > 1000 and full.startswith(data[:MAX_STRING]) and full.rstrip().endswith("</robot>")


def test_decode_judges_e2e_like_a_listener_and_still_shows_the_values(tmp_path, capsys, spec):
    from ammr.protocol.messages import Heartbeat, NodeState

    codec = Codec(spec)
    path = tmp_path / "e2e.mcap"
    with McapRecorder(path, spec, t0_unix_ns=0) as rec:
        arb, data = codec.encode(Heartbeat(1, NodeState.OPERATIONAL, 1.0, 0, 0))
        rec.record_frame(0.1, Frame(arb, data))
        rec.record_frame(0.2, Frame(arb, data))                            # same counter: repeated
        rec.record_frame(0.3, Frame(arb, data[:-1] + bytes([data[-1] ^ 0xFF])))   # corrupt
        rec.record_frame(0.4, Frame(0x7FF, b"\x00"))                       # not in the spec
    rc, out, _ = run(capsys, "decode", path)
    lines = [ln for ln in out.splitlines() if "/can/" in ln]    # (the robot description and static TF aside)
    assert rc == 0 and len(lines) == 4
    assert "Heartbeat(node=1, node_state=OPERATIONAL" in lines[0] and "rejected" not in lines[0]
    assert "Heartbeat(node=1" in lines[1] and "rejected: SequenceError" in lines[1]
    assert "rejected:" in lines[2] and "Heartbeat(" not in lines[2]
    assert "0x7FF ?" in lines[3] and "rejected: UnknownFrameError" in lines[3]


# -- replay ----------------------------------------------------------------------------------
def test_replay_reproduces_the_recorded_odometry_exactly(session, capsys):
    with LogFile(session.path) as log:
        res = replay(log)
    assert res.frames == session.counts["/can/can0/rx"]
    assert res.recorded == res.compared == len(res.odometry) == len(session.odometry)
    assert res.unmatched == 0 and res.max_position_error_m <= 1e-9 and res.max_yaw_error_rad < 1e-12
    last = session.odometry[-1].pose
    assert res.final_pose == (last.x_m, last.y_m, last.yaw_rad)
    assert res.joints == len(session.joints) and res.imu == len(session.imu) and res.dose == len(session.dose)
    assert all(v == 0 for k, v in res.rx.items() if k not in ("frames", "not_for_host"))
    rc, out, _ = run(capsys, "replay", session.path, "--odometry")
    assert rc == 0 and "-> MATCH" in out
    assert sum(1 for ln in out.splitlines() if "  x " in ln and " yaw " in ln) == len(session.odometry)


def test_replay_says_different_when_frames_are_missing(session, tmp_path, capsys, spec):
    enc = spec.frame("WheelEncoders").frame_id
    path = tmp_path / "lossy.mcap"
    dropped = 0
    with McapRecorder(path, spec, t0_unix_ns=T0_NS) as rec:
        for i, s in enumerate(session.frames):
            if s.sender == "host":
                continue
            if s.arbitration_id == enc and i % 7 == 0 and s.t_s > 1.0:
                dropped += 1
                continue
            rec.record_frame(s.t_s, s.frame, "rx")
        for st in session.odometry:
            rec.record_odometry(st)
    assert dropped
    rc, out, _ = run(capsys, "replay", path)
    assert rc == 1 and "DIFFERENT" in out and "unmatched" in out


def test_replay_of_frames_stamped_by_a_sniffer_pairs_samples_by_nearest_time(session, tmp_path, capsys, spec):
    path = tmp_path / "sniffed.mcap"
    with McapRecorder(path, spec, t0_unix_ns=T0_NS) as rec:
        for s in session.frames:
            if s.sender != "host":
                rec.record_frame(s.t_s + 0.00031, s.frame, "rx")   # a sniffer sees them a little later
        for st in session.odometry:
            rec.record_odometry(st)
    with LogFile(path) as log:
        res = replay(log)
    assert res.compared == 0 and res.nearest == res.recorded == len(session.odometry)
    assert res.nearest_max_position_error_m == 0.0 and 0.0003 < res.nearest_max_dt_s < 0.0004
    rc, out, _ = run(capsys, "replay", path)
    assert rc == 0 and "no stamp in common" in out and "-> MATCH" in out


def test_an_unfinished_log_is_read_as_far_as_it_goes(session, tmp_path, capsys):
    data = session.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    rc, out, err = run(capsys, "info", cut)
    assert rc == 0 and "unfinished" in out and "did not finish" in err
    n = int(next(ln for ln in out.splitlines() if ln.startswith("messages:")).split()[1])
    assert 0 < n < sum(session.counts.values())
    rc, out, err = run(capsys, "replay", cut)
    assert rc == 0 and "-> MATCH" in out


# -- plot ------------------------------------------------------------------------------------
def test_plot_writes_a_csv_of_the_path_and_the_dose_readings(session, tmp_path, capsys):
    out_csv = tmp_path / "p.csv"
    rc, out, _ = run(capsys, "plot", session.path, "--out", out_csv)
    assert rc == 0 and f"wrote {out_csv}" in out
    rows = out_csv.read_text().splitlines()
    assert rows[1].startswith("kind,t_s,x_m,y_m")
    odom = [r for r in rows if r.startswith("odom,")]
    dose = [r for r in rows if r.startswith("dose,")]
    assert len(odom) == len(session.odometry) and len(dose) == len(session.dose)
    assert float(odom[-1].split(",")[2]) == session.odometry[-1].pose.x_m
    assert float(dose[0].split(",")[5]) == session.dose[0].dose_rate_usv_h


def test_plot_without_matplotlib_falls_back_to_csv_or_names_the_extra(session, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(log_cmd, "_have_matplotlib", lambda: False)
    src = tmp_path / "s.mcap"
    src.write_bytes(session.path.read_bytes())
    rc, _, err = run(capsys, "plot", src)
    assert rc == 0 and (tmp_path / "s.csv").exists() and "ammr-hil[plot]" in err
    rc, _, err = run(capsys, "plot", src, "--out", tmp_path / "p.png")
    assert rc == 1 and err.startswith("error: ") and "ammr-hil[plot]" in err and "p.png" in err
    assert not (tmp_path / "p.png").exists()


def test_plot_writes_a_png_with_matplotlib(session, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    png = tmp_path / "p.png"
    rc, _, _ = run(capsys, "plot", session.path, "--out", png)
    assert rc == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- logs that are not ours, and bad input ------------------------------------------------------
def test_a_foreign_ros2_log_is_summarised_and_decoded_but_not_replayed(tmp_path, capsys):
    from mcap_ros2.writer import Writer

    path = tmp_path / "chatter.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for i in range(3):
            w.write_message("/chatter", schema, {"data": f"hello {i}"}, log_time=10**9 + i)
        w.finish()
    rc, out, _ = run(capsys, "info", path)
    assert rc == 0 and "/chatter" in out and "std_msgs/msg/String" in out
    rc, out, _ = run(capsys, "decode", path)
    assert rc == 0 and out.splitlines()[2].endswith('/chatter  {"data": "hello 2"}')
    rc, _, err = run(capsys, "replay", path)
    assert rc == 1 and err.startswith("error: ") and str(path) in err and "/can/<bus>/rx" in err
    rc, _, err = run(capsys, "plot", path)
    assert rc == 1 and "neither /odom nor /dose_rate" in err


def test_bad_input_is_one_error_line_naming_the_file_or_topic(session, tmp_path, capsys):
    missing = tmp_path / "nope.mcap"
    rc, _, err = run(capsys, "info", missing)
    assert rc == 1 and err == f"error: {missing}: no such file\n"
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    for action in ("info", "decode", "replay", "plot"):
        rc, _, err = run(capsys, action, text)
        assert rc == 1 and err.startswith(f"error: {text}: not an MCAP file"), action
    rc, _, err = run(capsys, "info", tmp_path)
    assert rc == 1 and "is a directory" in err
    rc, _, err = run(capsys, "decode", session.path, "--topic", "/cmd_vel")
    assert rc == 1 and "'/cmd_vel'" in err and str(session.path) in err and "/odom" in err
    with pytest.raises(SystemExit):
        main(["log", "decode", str(session.path), "--limit", "-1"])
    capsys.readouterr()


def test_to_dict_turns_decoded_messages_into_plain_data():
    from types import SimpleNamespace

    class Msg(SimpleNamespace):
        __slots__ = ("a", "b")

    m = Msg()
    m.a, m.b = [1.5, math.inf], b"\x01\x02"
    assert to_dict(m) == {"a": [1.5, math.inf], "b": [1, 2]}


def test_demo_record_writes_a_log_that_replays(tmp_path, capsys, monkeypatch):
    """`ammr demo --record` wires the recorder to the rig (the demo program itself is cut short)."""
    cut_demo_short(monkeypatch, 10)
    path = tmp_path / "demo.mcap"
    assert main(["demo", "--lockstep", "--quiet", "--record", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"log: {path}" in out and "raw CAN frames" in out
    rc, out, _ = run(capsys, "replay", path)
    assert rc == 0 and "-> MATCH" in out and "0 of 0" not in out
