"""A crash loses at most ``chunk_duration_s`` (+ the driver's idle poll) of a recording,
whatever the traffic, and the crashed file still replays.

Two levels: the recorder on its own, where the bytes on disk at any moment are exactly what a
``kill -9`` leaves (the page cache survives the process), swept over traffic from a quiet bus to
a saturated one; and ``ammr bridge --record`` really killed with SIGKILL (bench/crash_loss.py
does the full measurement: 5 kills per traffic level)."""

from __future__ import annotations

import random
import shutil
import signal
import subprocess
import sys
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.bridge.log_reader import LogFile, replay
from ammr.bridge.recorder import McapRecorder
from ammr.protocol.frame import Frame

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)


def _newest_and_all(path, tmp_path) -> tuple[list[int], LogFile]:
    snap = tmp_path / f"snap-{random.randrange(1 << 30)}.mcap"
    shutil.copyfile(path, snap)            # the file as a crash at this moment leaves it
    log = LogFile(snap)
    # (the CAN frames this test sends; the recorder's own start -- robot description, static TF -- aside)
    times = [m.log_time for _, ch, m, _ in log.messages(decode=False) if ch.topic.startswith("/can/")]
    return times, log


@settings(max_examples=8)
@given(rate_hz=st.sampled_from([0.5, 3.0, 40.0, 2200.0, 9000.0]), chunk_s=st.sampled_from([0.25, 0.5, 1.0]),
       seed=st.integers(0, 2**16))
def test_every_message_older_than_one_chunk_duration_is_on_disk_at_any_moment(tmp_path_factory, rate_hz, chunk_s,
                                                                                 seed):
    tmp_path = tmp_path_factory.mktemp("crash")
    rng = random.Random(seed)
    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, t0_unix_ns=0, chunk_duration_s=chunk_s)   # chunk_size: mcap's 1 MiB
    poll_s = 0.1                              # how often an idle driver calls flush_due (the runtime's)
    t, next_poll = 0.0, 0.0
    sent: list[int] = []
    snapshots = sorted(rng.uniform(0.2, 1.6) for _ in range(3))
    for t_snap in snapshots:
        while t < t_snap:
            # Messages at jittered intervals; between them the driver polls as the runtime's
            # recording thread does when its queue is empty.
            t_next = t + rng.expovariate(rate_hz)
            while next_poll < min(t_next, t_snap):
                rec.flush_due(next_poll)
                next_poll += poll_s
            if t_next >= t_snap:
                t = t_snap
                break
            t = t_next
            rec.record_frame(t, Frame(0x123, bytes(8), t, "can0"), "rx")
            sent.append(rec.ns(t))
        on_disk, log = _newest_and_all(path, tmp_path)
        with log:
            assert not log.finished
            assert "ammr.recording" in log.metadata      # written and flushed at the start
        bound_ns = rec.ns(t_snap) - round((chunk_s + poll_s) * 1e9) - 1
        must = [x for x in sent if x <= bound_ns]
        assert on_disk[:len(must)] == must, (rate_hz, chunk_s, t_snap, len(must), len(on_disk))
    rec.finish()


def test_chunk_duration_is_checked_and_none_keeps_size_only_chunks(tmp_path):
    from ammr.errors import InputError

    for bad in (0, -1.0, float("nan"), "1", True, 61.0):
        with pytest.raises(InputError, match="chunk_duration_s"):
            McapRecorder(tmp_path / "x.mcap", t0_unix_ns=0, chunk_duration_s=bad)
    rec = McapRecorder(tmp_path / "y.mcap", t0_unix_ns=0, chunk_duration_s=None)
    for i in range(100):
        rec.record_frame(i * 0.1, Frame(0x123, bytes(8)), "rx")
    assert not rec.flush_due(20.0) and rec.flushes == 0
    rec.finish()


# -- the real thing: ammr bridge --record, SIGKILL -------------------------------------------------
def _kill_after(args: list[str], wait_s: float, tmp_path) -> tuple[float, LogFile]:
    path = tmp_path / "crashed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "ammr.tools.cli", "bridge", *args, "--record", str(path),
                             "--status", "off"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for line in proc.stdout:
            if "ammr bridge: running" in line:
                break
        else:
            pytest.fail(f"ammr bridge exited {proc.wait()} before running")
        time.sleep(wait_s)
        kill_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    log = LogFile(path)
    last = max(m.log_time for _, _, m, _ in log.messages(decode=False))
    clock = log.metadata["ammr.clock"]     # the runner's clock on the wall clock
    last_wall = last - log.t0_ns + int(clock["runner_t0_unix_ns"])
    return (kill_ns - last_wall) / 1e9, log


def _serve_plant():
    proc = subprocess.Popen([sys.executable, "-m", "ammr.tools.cli", "plant", "--serve", "127.0.0.1:0", "--status",
                             "off"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in proc.stdout:
        if "ws://" in line:
            return proc, line[line.index("ws://"):].split()[0].rstrip("),")
    proc.kill()
    pytest.fail("ammr plant --serve printed no URL")


@pytest.mark.parametrize("traffic", ["quiet", "demo"])
def test_kill_9_of_the_recording_bridge_loses_at_most_one_second_and_the_file_replays(tmp_path, traffic):
    # The margin: chunks close every 0.25 s of log time (or after 0.1 s idle), so ~0.35 s plus the
    # recording thread's lag on a loaded machine; before, a quiet bus lost everything (1 MiB
    # chunks never filled) and the demo's traffic up to ~3.5 s.
    plant = None
    try:
        if traffic == "quiet":
            args = ["--interface", "virtual", "--channel", f"crash-{random.randrange(1 << 30)}"]
        else:
            plant, url = _serve_plant()
            args = ["--interface", "remote", "--channel", url, "--enable", "--twist", "0.2,0,0"]
        loss_s, log = _kill_after(args, random.uniform(1.5, 2.5), tmp_path)
    finally:
        if plant is not None:
            plant.kill()
            plant.wait()
    with log:
        assert not log.finished
        assert loss_s <= 1.0, f"{loss_s:.3f} s lost at {traffic} traffic"
        assert log.metadata["ammr.bridge"]["odometry_method"] == "exact"
        if traffic == "demo":
            res = replay(log)
            assert res.frames > 1000 and len(res.odometry) > 50


# -- repair -------------------------------------------------------------------------------------
def _crashed_copy(tmp_path, session_path, cut: int) -> "Path":
    """The session file as a crash leaves it: no summary, cut ``cut`` bytes into the data."""
    data = session_path.read_bytes()
    out = tmp_path / f"cut-{cut}.mcap"
    out.write_bytes(data[:cut])
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from support_recording import record_session

    return record_session(tmp_path_factory.mktemp("rep") / "session.mcap", chunk_duration_s=0.25)


def test_repair_makes_a_crashed_file_that_every_reader_opens_with_all_it_held(recorded, tmp_path):
    from mcap.reader import NonSeekingReader, make_reader
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory

    from ammr.bridge.log_convert import repair

    size = recorded.path.stat().st_size
    rng = random.Random(3)
    for cut in sorted(rng.randrange(2000, size - 200) for _ in range(3)):
        crashed = _crashed_copy(tmp_path, recorded.path, cut)
        with open(crashed, "rb") as f:
            with pytest.raises(Exception):               # the reason for repair: no summary
                make_reader(f).get_summary().statistics  # noqa: B018
        with LogFile(crashed) as log:                      # ammr log reads it linearly
            held = [(ch.topic, m.log_time, m.data) for _, ch, m, _ in log.messages(decode=False)]
            meta = log.metadata
        res = repair(crashed, tmp_path / f"fixed-{cut}.mcap")
        assert not res.was_finished and res.messages == len(held) and res.error
        with open(res.out, "rb") as f:
            r = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = r.get_summary()
            assert summary.statistics.message_count == len(held)
            assert summary.chunk_indexes and all(ci.message_index_offsets for ci in summary.chunk_indexes)
            got = [(ch.topic, m.log_time, m.data) for _, ch, m in r.iter_messages(log_time_order=False)]
            assert got == held
            assert {m.name: dict(m.metadata) for m in r.iter_metadata()} == meta
            assert sum(1 for _ in r.iter_decoded_messages()) == len(held)
        with open(res.out, "rb") as f:                    # the streaming readers, to the end
            assert sum(1 for _ in NonSeekingReader(f).iter_messages()) == len(held)
        with open(res.out, "rb") as f:
            assert type(list(StreamReader(f).records)[-1]).__name__ == "Footer"


def test_repair_cli_and_its_errors(recorded, tmp_path, capsys):
    from ammr.tools.cli import main

    crashed = _crashed_copy(tmp_path, recorded.path, recorded.path.stat().st_size // 2)
    assert main(["log", "repair", str(crashed)]) == 0
    out = capsys.readouterr().out
    fixed = crashed.with_name(crashed.stem + ".repaired.mcap")
    assert f"wrote {fixed}" in out and "read " in out
    assert main(["log", "info", str(fixed)]) == 0
    assert "unfinished" not in capsys.readouterr().out
    assert main(["log", "replay", str(fixed)]) == 0     # the bridge options were at the start
    assert main(["log", "repair", str(recorded.path), "-o", str(tmp_path / "copy.mcap")]) == 0
    assert "finished already" in capsys.readouterr().out
    (tmp_path / "junk.mcap").write_bytes(b"not mcap at all")
    for argv, what in ((["log", "repair", str(tmp_path / "nope.mcap")], "no such file"),
                       (["log", "repair", str(tmp_path / "junk.mcap")], "not an MCAP file"),
                       (["log", "repair", str(crashed), "-o", str(crashed)], "must not overwrite")):
        assert main(argv) == 1
        assert what in capsys.readouterr().err
