"""Raw-frame payloads a log reader meets in MCAP files from other writers.

The readers (``iter_can_frames``: export, play, replay, import's comparisons) parse a
``can_msgs/Frame`` by hand in little-endian CDR and fall back to mcap_ros2's decoder. So:

- a frame in big-endian CDR (the other byte order CDR allows) reads as the same frame;
- a payload that is no ``can_msgs/Frame`` at all -- any length, any bytes, mixed among good ones --
  is an :class:`~ammr.errors.InputError` naming the file, the topic and the log time (a clear
  ``error:`` line and exit 1 from ``ammr log``), never another exception;

in each of the readers' paths: indexed chunks (numpy over the message indexes), chunks without
message indexes (struct, chunk by chunk), a file without chunks (mcap's reader) and an unfinished
one (read linearly).
"""

from __future__ import annotations

import random
import struct
import zlib
from pathlib import Path

import pytest
from mcap.writer import IndexType, Writer
from mcap_ros2._dynamic import serialize_dynamic

from ammr.bridge.log_reader import LogFile, iter_can_frames
from ammr.bridge.ros2_schemas import SCHEMAS
from ammr.errors import InputError
from ammr.tools.cli import main

FRAME = "can_msgs/msg/Frame"


def _cdr_be(bus: str, fid: int, rtr: bool, ext: bool, err: bool, data: bytes, sec: int, nsec: int) -> bytes:
    """A can_msgs/Frame in big-endian plain CDR, written out field by field (alignment from the
    end of the 4-byte encapsulation header)."""
    name = bus.encode() + b"\0"
    body = struct.pack(">iII", sec, nsec, len(name)) + name
    body += b"\0" * (-len(body) % 4)
    body += struct.pack(">I???B", fid, rtr, ext, err, len(data)) + data.ljust(8, b"\0")
    return b"\x00\x00\x00\x00" + body


LAYOUTS = {"chunks": {}, "no-chunks": {"use_chunking": False},
           # chunks without message indexes (another writer's choice): a third reading path
           "chunks-no-message-index": {"index_types": IndexType.ALL & ~IndexType.MESSAGE}}


def _write(path: Path, payloads: list[tuple[int, bytes]], *, layout: str, schema: str = FRAME,
           topic: str = "/can/can0/rx", finished: bool = True) -> None:
    """One channel's messages; ``finished`` False: no footer nor summary (a crashed recording)."""
    with open(path, "wb") as f:
        w = Writer(f, **LAYOUTS[layout])
        w.start()
        sid = w.register_schema(schema, "ros2msg", SCHEMAS[schema].encode())
        cid = w.register_channel(topic, "cdr", sid)
        for t, data in payloads:
            w.add_message(cid, log_time=t, data=data, publish_time=t)
        if finished:
            w.finish()


def _frames(seed: int, n: int) -> list[tuple[str, int, bool, bool, bool, bytes, int]]:
    rng = random.Random(seed)
    out = []
    for k in range(n):
        ext = rng.random() < 0.3
        fid = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        out.append((rng.choice(["can0", "can1", "x"]), fid, rng.random() < 0.1, ext, rng.random() < 0.05, data,
                    1_700_000_000_000_000_000 + 1_000_000 * k + rng.randrange(1000)))
    return out


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_big_endian_frames_read_as_the_little_endian_ones(tmp_path, seed, layout):
    frames = _frames(seed, 200)
    le = tmp_path / "le.mcap"           # the reference: mcap_ros2's own (little-endian) encoder
    encode = serialize_dynamic(FRAME, SCHEMAS[FRAME])[FRAME]
    _write(le, [(t, encode({"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": bus},
                            "id": fid, "is_rtr": rtr, "is_extended": ext, "is_error": err, "dlc": len(data),
                            "data": list(data.ljust(8, b"\0"))}))
                for bus, fid, rtr, ext, err, data, t in frames], layout=layout)
    be = tmp_path / "be.mcap"
    _write(be, [(t, _cdr_be(bus, fid, rtr, ext, err, data, t // 10**9, t % 10**9))
                for bus, fid, rtr, ext, err, data, t in frames], layout=layout)
    with LogFile(le) as a, LogFile(be) as b:
        got_le, got_be = list(iter_can_frames(a)), list(iter_can_frames(b))
    assert len(got_be) == len(frames)
    assert got_be == got_le
    assert [(r.bus, r.arbitration_id, r.data, r.is_extended, r.is_remote, r.is_error) for r in got_be] == \
        [(bus, fid, data, ext, rtr, err) for bus, fid, rtr, ext, err, data, _ in frames]


def _garbage(rng: random.Random) -> bytes:
    kind = rng.randrange(4)
    if kind == 0:                        # any bytes, any length
        return bytes(rng.randrange(256) for _ in range(rng.randrange(64)))
    if kind == 1:                        # a little-endian CDR header, then too little or nonsense
        return b"\x00\x01\x00\x00" + bytes(rng.randrange(256) for _ in range(rng.randrange(40)))
    if kind == 2:                        # a good frame cut short
        good = _cdr_be("can0", 0x123, False, False, False, b"\x01\x02", 1, 2)
        return good[:rng.randrange(len(good))]
    return b"\x00\x01\x00\x00" + struct.pack("<iII", 1, 2, 0x7FFFFFF0) + b"can0\0"   # a string longer than the message


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("seed", range(6))
def test_a_payload_that_is_no_frame_is_an_input_error_naming_topic_and_time(tmp_path, seed, layout):
    rng = random.Random(seed)
    good = [(t, _cdr_be("can0", 0x100 + k, False, False, False, b"\x05", 1, k))
            for k, t in enumerate(range(1000, 1000 + 40))]
    bad_at = sorted(rng.sample(range(len(good)), rng.randrange(1, 4)))
    payloads = list(good)
    for i in bad_at:
        payloads[i] = (payloads[i][0], _garbage(rng))
    path = tmp_path / "mixed.mcap"
    _write(path, payloads, layout=layout)
    with LogFile(path) as log:
        try:
            got = list(iter_can_frames(log))
        except InputError as exc:
            msg = str(exc)
            assert "/can/can0/rx" in msg and str(path) in msg
            assert any(f"log time {payloads[i][0]}" in msg for i in bad_at), msg
        else:
            # (a random payload can happen to be a well-formed frame: then it is read as one)
            assert len(got) == len(payloads)


def test_ammr_log_says_which_message_is_not_a_frame_and_exits_1(tmp_path, capsys):
    path = tmp_path / "bad.mcap"
    _write(path, [(1000, b"\x00\x01\x00\x00\x09\x09\x09")], layout="chunks")
    for argv in (["log", "export", str(path), "--to", "log", "-o", str(tmp_path / "out.log")],
                 ["log", "replay", str(path)]):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert "error:" in err and "/can/can0/rx message at log time 1000 does not decode as can_msgs/msg/Frame" in err


# -- the decoded topics: the same rule for every schema the reader decodes ----------------------
DECODED = ["nav_msgs/msg/Odometry", "sensor_msgs/msg/JointState", "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/Imu"]


@pytest.mark.parametrize("how", ["chunks", "no-chunks", "unfinished"])
@pytest.mark.parametrize("schema", DECODED)
def test_a_decoded_topic_message_that_does_not_decode_is_an_input_error_not_the_end_of_the_file(tmp_path, schema,
                                                                                                  how):
    rng = random.Random(zlib.crc32(f"{schema} {how}".encode()))      # (str hashes change per process)
    topic = "/t"
    bad_t = 1000 + rng.randrange(5, 15)
    payloads = [(t, b"\x00\x01\x00\x00" + bytes(rng.randrange(256) for _ in range(rng.randrange(12)))
                 if t == bad_t else b"") for t in range(1000, 1020)]
    # the good ones: mcap_ros2's encoding of an all-default message of the schema
    good = serialize_dynamic(schema, SCHEMAS[schema])[schema]({})
    payloads = [(t, d or good) for t, d in payloads]
    path = tmp_path / "log.mcap"
    _write(path, payloads, layout="no-chunks" if how == "unfinished" else how, schema=schema, topic=topic,
           finished=how != "unfinished")
    seen = []
    with LogFile(path) as log:
        assert log.finished == (how != "unfinished")
        with pytest.raises(InputError, match=f"a {topic} message at log time {bad_t} does not decode as {schema}"):
            for _, _, msg, _ in log.messages():
                seen.append(msg.log_time)
        assert seen == list(range(1000, bad_t))        # every message before it, in order
        assert [m.log_time for _, _, m, _ in log.messages(decode=False)] == list(range(1000, 1020))


def test_a_channel_nothing_decodes_is_named(tmp_path, capsys):
    path = tmp_path / "json.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/odom", "json", w.register_schema("nav_msgs/msg/Odometry", "jsonschema", b"{}"))
        w.add_message(cid, log_time=5, data=b"{}", publish_time=5)
        w.finish()
    assert main(["log", "decode", str(path)]) == 1
    err = capsys.readouterr().err
    assert "topic /odom cannot be decoded (message encoding 'json'" in err
