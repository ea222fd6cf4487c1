"""``ammr log play``: the recorded frames onto a bus at their recorded timing -- the selection
(window, board, direction) and the schedule exactly, on a fake clock; then the real thing on
python-can's virtual bus, with margins a shared machine keeps."""

from __future__ import annotations

import statistics
import threading
import time

import can
import pytest

from ammr.bridge.log_play import Player, schedule, select_frames
from ammr.bridge.log_reader import LogFile, iter_can_frames
from ammr.errors import InputError
from ammr.firmware_spec import default_spec
from support_recording import record_session

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)

SPEC = default_spec()


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    s = record_session(tmp_path_factory.mktemp("play") / "session.mcap", drive_s=1.0)
    with LogFile(s.path) as log:
        return s.path, list(iter_can_frames(log))


def test_selection_by_window_board_and_direction(frames):
    _, all_frames = frames
    sender = {f.frame_id: f.sender for f in SPEC.frames.values()}
    for start, end, boards, dirs in ((None, None, None, ("rx", "tx")), (0.5, 1.2, None, ("rx",)),
                                     (None, 1.0, ["wheel"], ("rx", "tx")), (0.2, None, ["host"], ("tx",)),
                                     (0.0, 2.0, ["arm", "sensor"], ("rx",))):
        got = select_frames(all_frames, SPEC, start_s=start, end_s=end, boards=boards, directions=dirs)
        want = [f for f in all_frames if (start is None or f.t_s >= start) and (end is None or f.t_s <= end)
                and f.direction in dirs and (boards is None or sender.get(f.arbitration_id) in boards)]
        assert got == want and got
    host = select_frames(all_frames, SPEC, boards=["host"])
    assert {f.direction for f in host} == {"tx"}
    for kw, what in (({"boards": ["gripper"]}, "not a node"), ({"directions": ("up",)}, "must be rx or tx"),
                     ({"start_s": 2.0, "end_s": 1.0}, "before --start")):
        with pytest.raises(InputError, match=what):
            select_frames(all_frames, SPEC, **kw)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


class SpyBus:
    def __init__(self, clock) -> None:
        self.clock = clock
        self.sent: list[tuple[float, can.Message]] = []

    def send(self, msg, timeout=None) -> None:
        self.sent.append((self.clock(), msg))


@pytest.mark.parametrize("speed", [0.5, 1.0, 3.0])
def test_each_frame_goes_out_at_its_recorded_offset_over_the_speed_on_a_fake_clock(frames, speed):
    _, all_frames = frames
    sel = select_frames(all_frames, SPEC, start_s=0.3, end_s=1.1)
    plan = schedule(sel, speed)
    assert [f for _, f in plan] == sel
    clock = FakeClock()
    bus = SpyBus(clock)
    st = Player({"can0": bus}, clock=clock, sleep=clock.sleep, spin_s=0.0).play(plan)
    assert st.sent == len(sel) and st.late == 0 and st.errors == 0
    t0 = bus.sent[0][0]
    for (t, msg), fr in zip(bus.sent, sel):
        assert (msg.arbitration_id, bytes(msg.data)) == (fr.arbitration_id, fr.data)
        assert t - t0 == pytest.approx((fr.t_s - sel[0].t_s) / speed, abs=1e-9)
    with pytest.raises(InputError, match="speed"):
        schedule(sel, 0.0)


def test_playback_on_a_virtual_bus_keeps_the_recorded_timing(frames):
    _, all_frames = frames
    sel = select_frames(all_frames, SPEC, start_s=0.2, end_s=1.0, directions=("rx",))
    ch = f"ammr-test-play-{time.monotonic_ns()}"
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    got: list[can.Message] = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            m = rx.recv(0.05)
            if m is not None:
                got.append(m)

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    try:
        st = Player({"can0": tx}).play(schedule(sel, 2.0))
        time.sleep(0.2)
    finally:
        stop.set()
        th.join(1.0)
        tx.shutdown()
        rx.shutdown()
    assert st.sent == len(sel) == len(got)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(f.arbitration_id, f.data) for f in sel]
    # python-can's virtual bus stamps a frame when it is sent: the gaps are the player's timing.
    want = [(f.t_s - sel[0].t_s) / 2.0 for f in sel]
    err = [abs((m.timestamp - got[0].timestamp) - w) for m, w in zip(got, want)]
    # Margins for a shared 2-core machine: the median within 2 ms, the whole run within 10 %
    # + 50 ms of the recorded 0.4 s, never early by more than the clocks' granularity.
    assert statistics.median(err) < 0.002, statistics.median(err)
    span = got[-1].timestamp - got[0].timestamp
    assert abs(span - want[-1]) < 0.1 * want[-1] + 0.05
    assert all((m.timestamp - got[0].timestamp) >= w - 1e-3 for m, w in zip(got, want))


def test_ammr_log_play_cli_on_a_served_bus(frames, capsys):
    from ammr.runtime.canbus import serve_remote
    from ammr.tools.cli import main

    path, all_frames = frames
    srv = serve_remote()
    listener = can.Bus(interface="remote", channel=srv.url)
    try:
        assert main(["log", "play", str(path), "-i", "remote", "-c", srv.url, "--start", "0.5", "--end", "0.8",
                     "--board", "wheel", "--speed", "4"]) == 0
        time.sleep(0.3)
        got = []
        while (m := listener.recv(0.1)) is not None:
            got.append(m)
    finally:
        listener.shutdown()
        srv.close()
    want = select_frames(all_frames, SPEC, start_s=0.5, end_s=0.8, boards=["wheel"], directions=("rx",))
    out = capsys.readouterr().out
    assert f"{len(want)} frames" in out and f"sent {len(want)} frames, 0 send errors" in out
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(f.arbitration_id, f.data) for f in want]
    assert main(["log", "play", str(path), "-i", "virtual", "-c", "x", "--start", "50"]) == 1
    assert "no frame matches" in capsys.readouterr().err
