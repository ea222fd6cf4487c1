"""Damaged logs: a field log that took a flipped bit, lost a span or was cut anywhere.

- Every ``ammr log`` reader (info, decode, replay, export, survey, repair) either works or says
  ``error: ...`` and exits 1 -- never a traceback (a zstd, lz4, struct or CRC
  error from deep inside a reader) -- whatever the damage: seeded cuts, byte flips and deleted
  spans anywhere in a recorded session.
- ``ammr log repair`` leaves out a chunk whose records do not read (its CRC, its compression)
  and keeps every other one: the copy holds exactly the messages of the undamaged chunks.
"""

from __future__ import annotations

import random
import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader

from ammr.bridge.log_convert import repair
from ammr.tools.cli import main
from support_recording import record_session

READERS = [["info"], ["decode", "--topic", "/odom"], ["replay"], ["export", "--to", "log", "-o", "{out}.log"],
           ["survey", "--no-png", "--out", "{out}-survey"], ["repair", "-o", "{out}.repaired.mcap"]]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    # 0.25 s chunks: a session of several, so that damage lands in one and spares the others
    return record_session(tmp_path_factory.mktemp("corrupt") / "session.mcap", drive_s=1.5, chunk_duration_s=0.25)


def _damage(src: bytes, rng: random.Random) -> tuple[str, bytes]:
    b = bytearray(src)
    kind = rng.choice(["cut", "flip", "delete"])
    if kind == "cut":
        return kind, bytes(b[:rng.randrange(8, len(b))])
    if kind == "flip":
        for _ in range(rng.randrange(1, 12)):
            b[rng.randrange(8, len(b))] ^= 1 << rng.randrange(8)
        return kind, bytes(b)
    i = rng.randrange(8, len(b))
    del b[i:i + rng.randrange(1, 4000)]
    return kind, bytes(b)


@pytest.mark.parametrize("seed", range(8))
def test_every_reader_says_error_or_works_on_a_damaged_log(recorded, tmp_path, capsys, seed):
    rng = random.Random(seed)
    src = recorded.path.read_bytes()
    for k in range(2):
        kind, data = _damage(src, rng)
        path = tmp_path / f"damaged-{k}.mcap"
        path.write_bytes(data)
        for argv in READERS:
            args = ["log", argv[0], str(path), *(a.format(out=tmp_path / f"out-{k}") for a in argv[1:])]
            rc = main(args)        # an exception other than the CLI's own errors fails the test here
            err = capsys.readouterr().err
            assert rc in (0, 1), (kind, args, rc, err)
            if rc == 1:
                assert err.startswith("error: ") and "Traceback" not in err, (kind, args, err)


def _chunks(path: Path) -> list:
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None
        return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _messages_per_chunk(path: Path) -> dict[int, int]:
    """The messages of each chunk, from its message indexes (16 bytes per message)."""
    out = {}
    with open(path, "rb") as f:
        for ci in _chunks(path):
            n = 0
            for off in ci.message_index_offsets.values():
                f.seek(off + 11)
                (nbytes,) = struct.unpack("<I", f.read(4))
                n += nbytes // 16
            out[ci.chunk_start_offset] = n
    return out


@pytest.mark.parametrize("seed", range(4))
def test_repair_leaves_out_the_damaged_chunks_and_keeps_every_other(recorded, tmp_path, seed, capsys):
    rng = random.Random(seed)
    chunks = _chunks(recorded.path)
    assert len(chunks) >= 5
    per_chunk = _messages_per_chunk(recorded.path)
    with open(recorded.path, "rb") as f:
        total = sum(make_reader(f).get_summary().statistics.channel_message_counts.values())
    assert sum(per_chunk.values()) == total
    hit = rng.sample(chunks, rng.randrange(1, 4))
    b = bytearray(recorded.path.read_bytes())
    for ci in hit:
        # a byte inside the compressed records (past the chunk's header): its length fields hold
        body_start = ci.chunk_start_offset + 9 + 32 + len(ci.compression) + 8
        b[rng.randrange(body_start + 4, ci.chunk_start_offset + ci.chunk_length)] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(b))
    res = repair(damaged, tmp_path / "fixed.mcap")
    assert sorted(at for at, _ in res.skipped_chunks) == sorted(ci.chunk_start_offset for ci in hit)
    assert res.messages == total - sum(per_chunk[ci.chunk_start_offset] for ci in hit)
    with open(res.out, "rb") as f:     # and the copy is a finished, indexed file every reader opens
        r = make_reader(f)
        assert sum(1 for _ in r.iter_messages()) == res.messages
    assert main(["log", "repair", str(damaged), "-o", str(tmp_path / "again.mcap")]) == 0
    err = capsys.readouterr().err
    assert err.count("warning: left out the chunk at byte") == len(hit)
