"""McapRecorder: a recorded lockstep session read back the way Foxglove and ros2 bag read it
(mcap's reader + mcap_ros2's ros2msg/CDR decoder), the embedded schemas, the hand-written CDR
encoders against mcap_ros2's reference encoder, and the recorder's API contract."""

from __future__ import annotations

import io
import itertools
import math
from collections import Counter

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from ammr.bridge.recorder import TOPICS, UR_JOINT_NAMES, McapRecorder, joint_names_for
from ammr.bridge.ros2_schemas import DEFINITIONS, RECORDED_TYPES, SCHEMAS, SEPARATOR, dependencies, full_text
from ammr.errors import InputError
from ammr.protocol.frame import Frame
from support_recording import T0_NS, record_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return record_session(tmp_path_factory.mktemp("rec") / "session.mcap")


@pytest.fixture(scope="module")
def decoded(session):
    """topic -> [(log_time, publish_time, sequence, decoded message, raw bytes)] in file order."""
    out: dict[str, list] = {}
    with open(session.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for item in reader.iter_decoded_messages(log_time_order=False):
            m = item.message
            out.setdefault(item.channel.topic, []).append(
                (m.log_time, m.publish_time, m.sequence, item.decoded_message, m.data))
    return out


def ns(t_s: float) -> int:
    return T0_NS + round(t_s * 1e9)


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


# -- the file --------------------------------------------------------------------------------
def test_file_is_a_ros2_profile_mcap_with_ros2msg_schemas_and_cdr_channels(session):
    with open(session.path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == sum(session.counts.values())
        topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert set(topics) == set(TOPICS) | {"/can/can0/rx", "/can/can0/tx"}
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
        for topic, sch in topics.items():
            assert sch.encoding == "ros2msg"
            assert sch.data.decode() == SCHEMAS[sch.name]
            assert sch.name == TOPICS.get(topic, "can_msgs/msg/Frame")
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["ammr.recording"]["t0_unix_ns"] == str(T0_NS)
        assert meta["ammr.recording"]["joint_names"] == ",".join(UR_JOINT_NAMES)
        assert meta["ammr.bridge"]["odometry_method"] == "exact"


def test_every_topic_has_messages_and_all_decode(session, decoded):
    for topic in list(TOPICS) + ["/can/can0/rx", "/can/can0/tx"]:
        assert decoded.get(topic), f"{topic}: no messages"
        assert len(decoded[topic]) == session.counts[topic]


def test_timestamps_are_integer_ns_monotonic_per_topic_and_equal_to_the_header_stamps(session, decoded):
    for topic, msgs in decoded.items():
        times = [m[0] for m in msgs]
        assert all(isinstance(t, int) for t in times)
        assert times == sorted(times), topic
        assert all(lt == pt for lt, pt, *_ in msgs), topic
        seqs = [m[2] for m in msgs]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), topic
        if topic == "/robot_description":      # std_msgs/String: no header
            continue
        for lt, _, _, d, _ in msgs:
            stamped = (d.transforms[0].header if topic in ("/tf", "/tf_static") else d.markers[0].header
                       if topic == "/dose_markers" else d if topic == "/events" else d.header)
            assert stamp_ns(stamped) == lt, topic
    can = [m[0] for m in decoded["/can/can0/rx"]]
    assert len(set(can)) == len(can)   # one bus: no two frames end at the same instant


# -- raw frames ------------------------------------------------------------------------------
def test_every_frame_on_the_bus_is_logged_once_with_its_direction_id_data_and_time(session, decoded):
    rx = [(s.t_s, s.frame.arbitration_id, s.frame.data) for s in session.frames if s.sender != "host"]
    tx = [(s.t_s, s.frame.arbitration_id, s.frame.data) for s in session.frames if s.sender == "host"]
    assert len(rx) + len(tx) == len(session.frames) and rx and tx

    def logged(topic):
        out = []
        for lt, _, _, d, _ in decoded[topic]:
            assert d.header.frame_id == "can0"
            assert not (d.is_rtr or d.is_extended or d.is_error)
            out.append((lt, d.id, bytes(d.data)[: d.dlc]))
        return out

    assert logged("/can/can0/rx") == [(ns(t), i, data) for t, i, data in rx]
    assert logged("/can/can0/tx") == [(ns(t), i, data) for t, i, data in tx]
    # The spec says which node sends each ID: the directions agree with it.
    spec = __import__("ammr.firmware_spec", fromlist=["default_spec"]).default_spec()
    assert {spec.by_id[i].sender for _, i, _ in tx} == {"host"}
    assert "host" not in {spec.by_id[i].sender for _, i, _ in rx}


def test_frames_of_several_buses_share_one_sequence_and_data_is_padded_to_8(tmp_path):
    buf = io.BytesIO()
    rec = McapRecorder(buf, t0_unix_ns=0)
    rec.record_frame(1.0, Frame(0x321, b"\x01\x02", 1.0, "can0"))
    rec.record_frame(1.0, Frame(0x123, bytes(8), 1.0, "can1"), "tx")   # a bus the spec does not have
    rec.record_frame(1.0, Frame(0x18FF0001, b"", 1.0, "can0"))         # extended ID, empty payload
    rec.finish()
    buf.seek(0)
    reader = make_reader(buf, decoder_factories=[DecoderFactory()])
    got = [(i.channel.topic, i.message.sequence, i.decoded_message.dlc, bytes(i.decoded_message.data),
            i.decoded_message.is_extended) for i in reader.iter_decoded_messages(log_time_order=False)
           if i.channel.topic.startswith("/can/")]
    assert got == [("/can/can0/rx", 1, 2, b"\x01\x02" + bytes(6), False), ("/can/can1/tx", 2, 8, bytes(8), False),
                   ("/can/can0/rx", 3, 0, bytes(8), True)]


# -- decoded topics --------------------------------------------------------------------------
def test_odometry_round_trips_exactly_as_odom_and_tf(session, decoded):
    odom = decoded["/odom"]
    tf = [m for m in decoded["/tf"] if m[3].transforms[0].child_frame_id == "base_link"]   # (the joints' aside)
    assert len(odom) == len(tf) == len(session.odometry) > 100
    for st, (lt, _, _, d, _), (lt2, _, _, t, _) in zip(session.odometry, odom, tf):
        assert lt == lt2 == ns(st.time_s)
        assert (d.header.frame_id, d.child_frame_id) == ("odom", "base_link")
        p, q = d.pose.pose.position, d.pose.pose.orientation
        assert (p.x, p.y, p.z) == (st.pose.x_m, st.pose.y_m, 0.0)
        assert (q.x, q.y) == (0.0, 0.0) and math.isclose(q.z ** 2 + q.w ** 2, 1.0, rel_tol=1e-15)
        assert abs(math.remainder(2 * math.atan2(q.z, q.w) - st.pose.yaw_rad, 2 * math.pi)) < 1e-15
        tw = d.twist.twist
        assert (tw.linear.x, tw.linear.y, tw.angular.z) == (st.twist.vx_m_s, st.twist.vy_m_s, st.twist.wz_rad_s)
        assert d.pose.covariance == [0.0] * 36
        (tr,) = t.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base_link")
        assert (tr.transform.translation.x, tr.transform.translation.y) == (p.x, p.y)
        assert (tr.transform.rotation.z, tr.transform.rotation.w) == (q.z, q.w)
    last = odom[-1][3].pose.pose.position
    assert math.hypot(last.x, last.y) > 0.3   # it did drive


def test_joint_states_imu_and_dose_carry_the_bridge_samples(session, decoded):
    n = len(UR_JOINT_NAMES)     # the arm's joints, then the wheels (tests/test_log_3d.py)
    assert [(m[0], tuple(m[3].position[:n]), tuple(m[3].velocity[:n]), tuple(m[3].effort[:n]))
            for m in decoded["/joint_states"]] \
        == [(ns(j.t_s), j.position_rad, j.velocity_rad_s, j.current_a) for j in session.joints]
    assert all(m[3].name[:n] == list(UR_JOINT_NAMES) for m in decoded["/joint_states"])
    imu = decoded["/imu"]
    assert len(imu) == len(session.imu) > 50
    from ammr.bridge.ros_interface import imu_variances

    from ammr.firmware_spec import default_spec

    gyro_var, accel_var = imu_variances(default_spec())
    assert gyro_var > 0 and accel_var > 0
    for (lt, _, _, d, _), s in zip(imu, session.imu):
        assert lt == ns(s.t_s) and d.header.frame_id == "imu_link"      # the ROS node's frame (on /tf_static)
        assert (d.angular_velocity.x, d.angular_velocity.y, d.angular_velocity.z) == s.gyro_rad_s
        assert (d.linear_acceleration.x, d.linear_acceleration.y, d.linear_acceleration.z) == s.accel_m_s2
        assert d.orientation_covariance[0] == -1.0   # no orientation estimate (sensor_msgs/Imu)
        # the ROS node's variances (robot.toml's noise densities), on the diagonal
        assert list(d.angular_velocity_covariance) == [gyro_var if i in (0, 4, 8) else 0.0 for i in range(9)]
        assert list(d.linear_acceleration_covariance) == [accel_var if i in (0, 4, 8) else 0.0 for i in range(9)]
    dose = decoded["/dose_rate"]
    assert len(dose) == len(session.dose) >= 3
    for (lt, _, _, d, _), s in zip(dose, session.dose):
        assert lt == ns(s.t_s) and d.header.frame_id == "odom"
        assert (d.dose_rate_usv_h, d.range, d.status, d.integration_time_s) == \
            (s.dose_rate_usv_h, s.dose_range, s.dose_status, s.integration_time_s)
        assert (d.position.x, d.position.y, d.position.z) == (*s.position_odom_m, 0.0)


def test_events_are_logs_of_the_bridge_events(session, decoded):
    got = [(m[0], m[3].name, m[3].msg, m[3].level) for m in decoded["/events"]]
    want = [(ns(e.t_s), "ammr_bridge", f"{e.kind}: {e.detail}" if e.detail else e.kind) for e in session.events]
    assert [g[:3] for g in got] == want
    assert {"enable", "node_alive"} <= {e.kind for e in session.events}
    assert all(g[3] in (20, 30, 40) for g in got)


def test_diagnostics_about_1_hz_with_every_node_and_the_bridge(session, decoded):
    diag = decoded["/diagnostics"]
    times = [m[0] / 1e9 for m in diag]
    # ~1 Hz plus one per node found/lost (3 boards come up at boot)
    assert session.t_end_s - 1 <= len(diag) <= session.t_end_s + 1 + 3 + 1
    assert max(b - a for a, b in itertools.pairwise(times)) <= 1.0 + 0.02
    last = diag[-1][3]
    names = [s.name for s in last.status]
    assert names == ["ammr/bridge", "ammr/wheel", "ammr/arm", "ammr/sensor", "ammr/recorder"]
    assert all(s.level == 0 for s in last.status), [(s.name, s.level, s.message) for s in last.status]
    wheel = {kv.key: kv.value for kv in last.status[1].values}
    assert wheel["state"] == "operational" and wheel["alive"] == "true" and wheel["e2e_crc_errors"] == "0"
    assert 5 < int(wheel["heartbeats"]) <= session.state.nodes["wheel"].heartbeats
    first = diag[0][3]
    assert any(s.level == 3 for s in first.status)   # boards not heard yet: STALE


# -- the encoders against mcap_ros2's reference encoder ------------------------------------------
def _to_dict(obj):
    slots = getattr(type(obj), "__slots__", None)
    if slots and not isinstance(obj, (str, bytes)):
        return {k: _to_dict(getattr(obj, k)) for k in slots}
    if isinstance(obj, list):
        return [_to_dict(x) for x in obj]
    return obj


def test_hand_written_cdr_is_byte_identical_to_mcap_ros2s_encoder(decoded):
    from mcap_ros2.writer import Writer

    picks = {topic: msgs[len(msgs) // 2] for topic, msgs in decoded.items()}
    buf = io.BytesIO()
    w = Writer(buf)
    schemas = {name: w.register_msgdef(name, text) for name, text in SCHEMAS.items()}
    for topic, (lt, _, _, d, _) in picks.items():
        w.write_message(topic, schemas[TOPICS.get(topic, "can_msgs/msg/Frame")], _to_dict(d), log_time=lt)
    w.finish()
    buf.seek(0)
    ref = {ch.topic: m.data for _, ch, m in make_reader(buf).iter_messages(log_time_order=False)}
    for topic, (_, _, _, _, raw) in picks.items():
        assert ref[topic] == raw, topic


# -- the schemas -----------------------------------------------------------------------------
def test_schema_texts_are_complete_ros2msg_concatenations():
    for name in RECORDED_TYPES:
        text = SCHEMAS[name]
        blocks = text.split(SEPARATOR + "\n")
        assert not blocks[0].startswith("MSG:")
        dep_names = [b.splitlines()[0].removeprefix("MSG: ") for b in blocks[1:]]
        assert all(b.startswith("MSG: ") for b in blocks[1:])
        assert len(dep_names) == len(set(dep_names))

        def closure(t, seen):
            for d in dependencies(t):
                if d not in seen:
                    seen.add(d)
                    closure(d, seen)
            return seen

        want = {f"{d.split('/')[0]}/{d.split('/')[2]}" for d in closure(name, set())}
        assert set(dep_names) == want, name
    assert "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec" in SCHEMAS["nav_msgs/msg/Odometry"]
    with pytest.raises(KeyError, match="no ROS 2 definition"):
        full_text("std_msgs/msg/Nope")


def test_every_definition_parses_and_dose_rate_constants_match_the_dbc_value_tables():
    from mcap_ros2._dynamic import generate_dynamic

    for name in DEFINITIONS:
        assert name in generate_dynamic(name, full_text(name))
    from ammr.protocol.messages import DoseRange, DoseStatus

    text = DEFINITIONS["ammr_msgs/msg/DoseRate"]
    consts = dict(line.split()[1].split("=") for line in text.splitlines() if line.startswith("uint8 ") and "=" in line)
    want = {f"RANGE_{e.name}": str(e.value) for e in DoseRange} | {f"STATUS_{e.name}": str(e.value) for e in DoseStatus}
    assert consts == want


def test_joint_names_ur_for_a_ur_arm_else_numbered(spec):
    assert joint_names_for(spec) == UR_JOINT_NAMES
    arm = spec.robot.arm
    import dataclasses

    other = dataclasses.replace(spec, robot=dataclasses.replace(spec.robot, arm=dataclasses.replace(arm, model="custom")))
    assert joint_names_for(other) == tuple(f"joint_{i}" for i in range(1, 7))


# -- the API contract ------------------------------------------------------------------------
def test_bad_arguments_raise_input_errors_naming_them(tmp_path):
    for kwargs, field in (({"t0_unix_ns": -1}, "t0_unix_ns"), ({"t0_unix_ns": 1.5}, "t0_unix_ns"),
                          ({"compression": "gzip"}, "compression"), ({"joint_names": ["a"]}, "joint_names"),
                          ({"diagnostics_period_s": 0}, "diagnostics_period_s")):
        with pytest.raises(InputError) as ei:
            McapRecorder(io.BytesIO(), **kwargs)
        assert ei.value.field == field
    with pytest.raises(InputError, match="cannot write the log"):
        McapRecorder(tmp_path / "no" / "such" / "dir.mcap")
    rec = McapRecorder(io.BytesIO(), t0_unix_ns=0)
    with pytest.raises(InputError, match="direction"):
        rec.record_frame(0.0, Frame(0x100, b""), "sideways")
    with pytest.raises(InputError, match="t_s"):
        rec.record_frame(math.nan, Frame(0x100, b""))
    with pytest.raises(InputError, match="before 1970"):
        rec.record_frame(-1.0, Frame(0x100, b""))


def test_finish_is_idempotent_closes_its_own_file_only_and_later_adds_raise_or_are_ignored(tmp_path):
    buf = io.BytesIO()
    rec = McapRecorder(buf, t0_unix_ns=0)
    rec.finish()
    rec.finish()
    assert not buf.closed and buf.getvalue().endswith(b"\x89MCAP0\r\n")
    with pytest.raises(InputError, match="finished"):
        rec.record_frame(0.0, Frame(0x100, b""))
    rec.tap("wheel", Frame(0x100, b""))   # a tap never raises
    assert rec.error is None
    with McapRecorder(tmp_path / "x.mcap", t0_unix_ns=0) as rec2:
        pass
    assert rec2.finished and rec2._stream.closed


def test_a_failing_disk_stops_the_recording_not_the_bridge():
    from ammr.hil_tests.rig import LockstepRig

    class FailingStream(io.BytesIO):
        limit = math.inf

        def write(self, b):
            if self.tell() > self.limit:
                raise OSError(28, "No space left on device")
            return super().write(b)

    rig = LockstepRig()
    stream = FailingStream()
    rec = McapRecorder(stream, rig.spec, t0_unix_ns=0, chunk_size=1024)
    stream.limit = stream.tell() + 4096       # the disk fills up after the start
    rec.attach(rig.core)
    rig.on_frame_seen(lambda s: rec.tap(s.sender, s.frame))
    rig.start()                           # would raise if the recorder's failure escaped
    rig.run_for(0.5)
    assert isinstance(rec.error, OSError)
    assert rig.core.state().nodes["wheel"].alive
    with pytest.raises(InputError, match="already attached"):
        rec.attach(rig.core)


def test_the_realtime_rig_reports_sniffed_frames_to_the_recorder(tmp_path):
    from ammr.hil_tests.realtime_rig import RealtimeRig

    rig = RealtimeRig.with_plant()
    try:
        rec = McapRecorder(tmp_path / "rt.mcap", rig.spec)
        rec.attach(rig.core)
        rig.on_frame_seen(lambda s: rec.tap(s.sender, s.frame))
        rig.run_for(0.4)
    finally:
        rig.close()
    rec.finish()
    assert rec.error is None
    # The sniffer cannot tell who sent a frame: the spec decides (the host's heartbeat is tx).
    assert rec.counts["/can/can0/tx"] > 0 and rec.counts["/can/can0/rx"] > 0
    with open(tmp_path / "rt.mcap", "rb") as f:
        ids = Counter(i.decoded_message.id for i in make_reader(f, decoder_factories=[DecoderFactory()])
                      .iter_decoded_messages(topics=["/can/can0/tx"]))
    assert rig.spec.frame("Heartbeat_Host").frame_id in ids


def test_dose_markers_are_spheres_at_the_detector_in_odom_coloured_by_rate(session, decoded):
    from ammr.bridge.recorder import dose_color

    doses, markers = decoded["/dose_rate"], decoded["/dose_markers"]
    assert len(markers) == len(doses) > 0
    odom = decoded["/odom"]
    from ammr.firmware_spec import default_spec

    dx, dy, dz = default_spec().robot.dose.xyz_m             # robot.toml [sensors.dose]
    ids = []
    for (lt, _, _, d, _), (mlt, _, _, ma, _) in zip(doses, markers):
        assert lt == mlt and len(ma.markers) == 1
        m = ma.markers[0]
        assert (m.header.frame_id, m.ns, m.type, m.action, m.lifetime.sec, m.lifetime.nanosec) == ("odom", "dose", 2,
                                                                                                   0, 0, 0)
        ids.append(m.id)
        prev = [o for o in odom if o[0] <= lt]
        q = prev[-1][3].pose.pose.orientation if prev else None
        yaw = 2 * math.atan2(q.z, q.w) if q is not None else 0.0
        x = d.position.x + math.cos(yaw) * dx - math.sin(yaw) * dy
        y = d.position.y + math.sin(yaw) * dx + math.cos(yaw) * dy
        assert (m.pose.position.x, m.pose.position.y, m.pose.position.z) == pytest.approx((x, y, dz), abs=1e-9)
        want = dose_color(d.dose_rate_usv_h) if d.status == 0 else (0.5, 0.5, 0.5, 0.6)
        assert (m.color.r, m.color.g, m.color.b, m.color.a) == pytest.approx(want, abs=1e-6)
    assert ids == list(range(len(ids)))
    # The colour scale: green at background, red from 100 uSv/h, monotonic in between.
    assert dose_color(0.05)[:3] == pytest.approx((0.0, 1.0, 0.0)) and dose_color(500)[:3] == pytest.approx((1, 0, 0))
    hues = [__import__("colorsys").rgb_to_hsv(*dose_color(10 ** e)[:3])[0] for e in (-1, -0.5, 0, 0.5, 1, 1.5, 2)]
    assert hues == sorted(hues, reverse=True)


def test_the_chunk_writer_writes_what_mcaps_writer_writes_with_every_index_right(session, tmp_path):
    # The recorder builds each chunk in bulk (bridge/mcap_writer.py). The same messages through
    # mcap's own Writer: the same messages come back, in file order and in log-time order, and
    # every index of our file is right -- each message index entry points at a Message record of
    # its channel with its log time (what Foxglove's indexed reader follows), the chunk indexes
    # match the chunks, the statistics match the messages, the CRCs check.
    import struct

    import zstandard
    from mcap.reader import make_reader as mr
    from mcap.writer import Writer

    with open(session.path, "rb") as f:
        r = mr(f, validate_crcs=True)
        summary = r.get_summary()
        ours = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, ch, m in r.iter_messages(
            log_time_order=False)]
        ours_sorted = [(ch.topic, m.log_time, m.sequence) for _, ch, m in r.iter_messages(log_time_order=True)]
        buf = io.BytesIO()
        w = Writer(buf)
        w.start(profile="ros2")
        sids = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        cids = {c.topic: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], c.metadata)
                for c in summary.channels.values()}
        for topic, lt, pt, seq, data in ours:
            w.add_message(cids[topic], lt, data, pt, seq)
        w.finish()
        buf.seek(0)
        r2 = mr(buf, validate_crcs=True)
        theirs = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, ch, m in r2.iter_messages(
            log_time_order=False)]
        assert ours == theirs and len(ours) > 1000
        assert ours_sorted == [(ch.topic, m.log_time, m.sequence) for _, ch, m in r2.iter_messages()]
        st, st2 = summary.statistics, r2.get_summary().statistics
        for k in ("message_count", "schema_count", "channel_count", "message_start_time", "message_end_time"):
            assert getattr(st, k) == getattr(st2, k), k
        assert (st.metadata_count, st.attachment_count) == (len(list(r.iter_metadata())), 1)
        assert dict(st.channel_message_counts) == {c: n for c, n in st2.channel_message_counts.items() if n}
        assert st.chunk_count == len(summary.chunk_indexes)
        # every index entry of every chunk, read the way an indexed reader reads it
        f.seek(0)
        raw = f.read()
        n_entries = 0
        for ci in summary.chunk_indexes:
            op, _, t0, t1, usize, _crc = struct.unpack_from("<BQQQQI", raw, ci.chunk_start_offset)
            assert (op, t0, t1, usize) == (6, ci.message_start_time, ci.message_end_time, ci.uncompressed_size)
            (clen,) = struct.unpack_from("<I", raw, ci.chunk_start_offset + 37)
            comp = raw[ci.chunk_start_offset + 41: ci.chunk_start_offset + 41 + clen].decode()
            body = raw[ci.chunk_start_offset + 49 + clen: ci.chunk_start_offset + ci.chunk_length]
            assert comp == ci.compression == "zstd" and len(body) == ci.compressed_size
            records = zstandard.ZstdDecompressor().decompress(body, max_output_size=usize)
            assert ci.message_index_length > 0
            for cid, off in ci.message_index_offsets.items():
                op, _, c, nbytes = struct.unpack_from("<BQHI", raw, off)
                assert op == 7 and c == cid
                for k in range(nbytes // 16):
                    lt, moff = struct.unpack_from("<QQ", raw, off + 15 + 16 * k)
                    assert ci.message_start_time <= lt <= ci.message_end_time
                    mop, _, mc, _, mlt = struct.unpack_from("<BQHIQ", records, moff)
                    assert (mop, mc, mlt) == (5, cid, lt)
                    n_entries += 1
        assert n_entries == st.message_count


def test_the_numpy_frame_reader_reads_what_mcaps_reader_reads(tmp_path):
    # ammr.bridge.log_reader reads CAN frames in numpy batches through the message indexes; mcap's
    # reader on the same file, for frames of two buses whose names differ in length, extended
    # IDs, short payloads, equal stamps, several chunks and a chunk with the decoded topics.
    import random

    from ammr.bridge.log_reader import LogFile, _can_batches, _frames_via_mcap, iter_can_frames

    rng = random.Random(3)
    path = tmp_path / "two.mcap"
    rec = McapRecorder(path, t0_unix_ns=5, chunk_size=2048)
    t = 0.0
    for k in range(3000):
        t += rng.choice([0.0, 1e-6, 1.7e-4])
        bus = rng.choice(["can0", "vcan10"])
        fid = rng.choice([0x100, 0x7FF, 0x18FF0001])
        rec.record_frame(t, Frame(fid, bytes(rng.randrange(256) for _ in range(rng.randrange(9))), t, bus),
                         rng.choice([None, "rx", "tx"]))
    rec.finish()
    with LogFile(path) as log:
        assert _can_batches(log, list(log.topics())) is None        # not only CAN topics: not this path
        assert _can_batches(log, [t for t in log.topics() if t.startswith("/can/")]) is not None
        fast = list(iter_can_frames(log))
        slow = list(_frames_via_mcap(log, [t for t in log.topics() if t.startswith("/can/")]))
    assert len(fast) == 3000 and fast == slow


# -- raw frames in bulk ----------------------------------------------------------------------
def _frame_mix(seed: int, n: int):
    """Seeded frames: two spec buses and one the spec lacks, both directions and the spec's
    choice, extended IDs, short and bytearray payloads, equal stamps, times that step back and
    gaps beyond 2**32 ns (a batch ends there); odd seeds on a 1 ms grid."""
    import random

    rng = random.Random(seed)
    t = 1.0
    out = []
    for _ in range(n):
        t += rng.choices([0.0, 1e-6, 1.3e-4, 1e-3, 2e-3, -5e-4, 4.5], [10, 10, 30, 20, 20, 5, 1])[0]
        bus = rng.choice(["can0", "can0", "can0", "can1", "vcan7"] if rng.random() < 0.2 else ["can0", "can1"])
        fid = rng.choice([0x100, 0x7FF, 0x18FF0001, 0x080, 0x123])
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        if seed % 2:
            t = round(t, 3)             # on a 1 ms grid: frames right at a chunk's deadline too
        out.append((max(t, 0.0), fid, bytearray(data) if rng.random() < 0.1 else data, bus,
                    rng.choice([None, "rx", "tx"])))
    return out


def _messages(buf: bytes) -> list:
    """Every message in file order, decoded by mcap_ros2: (topic, log time, sequence, data, decoded)."""
    reader = make_reader(io.BytesIO(buf), decoder_factories=[DecoderFactory()])
    return [(i.channel.topic, i.message.log_time, i.message.sequence, i.message.data, repr(i.decoded_message))
            for i in reader.iter_decoded_messages(log_time_order=False)]


@pytest.mark.parametrize("layout", ["frames", "batch"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_frames_in_bulk_make_the_file_frame_by_frame_recording_makes(layout, seed):
    # record_frames / frame_block (the import's path) against record_frame one by one: the same
    # bytes, so the same messages for any reader -- with chunks closed on time and on size inside
    # a block, a bus the recorder first sees inside a block, and decoded messages between frames
    # (frame_block's due: they land after the frames before them).
    from ammr.bridge.state import BridgeEvent

    frames = _frame_mix(seed, 4000)
    kw = {"t0_unix_ns": T0_NS, "can_layout": layout, "chunk_size": 9000, "chunk_duration_s": 0.05}
    cuts = sorted({0, len(frames), *(i * 331 % len(frames) for i in range(1, 9))})
    events = set(range(7, len(frames), 97))

    one, bulk = io.BytesIO(), io.BytesIO()
    rec = McapRecorder(one, **kw)
    for i, (t, fid, data, bus, d) in enumerate(frames):
        rec.record_frame(t, Frame(fid, data, t, bus), d)
        if i in events:
            rec.record_event(BridgeEvent(t, "node_lost", f"frame {i}"))
    rec.finish()

    rec = McapRecorder(bulk, **kw)
    spec_dirs = ["tx" if f in rec._host_tx else "rx" for _, f, _, _, _ in frames]
    for a, b in zip(cuts, cuts[1:]):
        part = frames[a:b]
        block = rec.frame_block([f[0] for f in part], [f[1] for f in part], [f[2] for f in part],
                                [f[3] for f in part], [d or spec_dirs[a + k] for k, (*_, d) in enumerate(part)])
        for i in range(a, b):
            if i in events:
                block.due = i - a + 1
                rec.record_event(BridgeEvent(frames[i][0], "node_lost", f"frame {i}"))
        block.close()
    rec.finish()
    assert bulk.getvalue() == one.getvalue()
    msgs = _messages(bulk.getvalue())
    assert len({m[0] for m in msgs if m[0].startswith("/can/vcan7/")}) == 2 and len(msgs) > 100
    with io.BytesIO(bulk.getvalue()) as f:
        assert make_reader(f).get_summary().statistics.chunk_count > 20


@pytest.mark.parametrize("limit", ["time", "size", "none"])
def test_record_frames_is_record_frame_for_one_bus_and_direction_and_checks_its_input(tmp_path, limit):
    from ammr.bridge.mcap_writer import can_dtype

    one, bulk = io.BytesIO(), io.BytesIO()
    frames = [(0.001 * k, 0x100 + k % 5, bytes([k % 256]) * (k % 9)) for k in range(1500)]
    # chunks of 0.1 s, of exactly 7 frames' records (a chunk closes past its size, not at it), or
    # one chunk for all (runs longer than the bulk path looks ahead at once)
    kw = {"time": {"chunk_duration_s": 0.1}, "none": {"chunk_duration_s": None},
          "size": {"chunk_duration_s": None, "chunk_size": 7 * can_dtype(b"can0").itemsize}}[limit]
    for buf, bulk_mode in ((one, False), (bulk, True)):     # (can0: a spec bus, so the bulk path)
        rec = McapRecorder(buf, t0_unix_ns=T0_NS, **kw)
        if bulk_mode:
            rec.record_frames([t for t, _, _ in frames], [f for _, f, _ in frames], [d for _, _, d in frames],
                              "can0", "tx")
        else:
            for t, fid, data in frames:
                rec.record_frame(t, Frame(fid, data, t, "can0"), "tx")
        rec.finish()
    assert bulk.getvalue() == one.getvalue()
    assert {m[0] for m in _messages(bulk.getvalue()) if m[0].startswith("/can/")} == {"/can/can0/tx"}
    rec = McapRecorder(tmp_path / "bad.mcap", t0_unix_ns=T0_NS)
    with pytest.raises(InputError, match="t_s = nan"):
        rec.record_frames([0.0, math.nan], [1, 2], [b"", b""], "can0")
    with pytest.raises(InputError, match="before 1970"):
        rec.record_frames([0.0, -2e9], [1, 2], [b"", b""], "can0")
    with pytest.raises(InputError, match="'up'"):
        rec.record_frames([0.0], [1], [b""], "can0", ["up"])
    with pytest.raises(InputError, match="as many"):
        rec.record_frames([0.0], [1, 2], [b""], "can0")
    assert rec.can_frames == 0                     # nothing of a bad block was recorded
    rec.finish()
    with pytest.raises(InputError, match="finished"):
        rec.record_frames([0.0], [1], [b""], "can0")
