"""Inline reception: the realtime runner reads file-descriptor buses in its loop thread (select),
with no reader thread. On the robot that is python-can's socketcan (tests/test_socketcan.py,
in the kernel); here an AF_UNIX datagram bus (tests/support_dgram.py) has the same shape, so the
mode's logic -- frames, jobs waking the select, stop, a failing bus handed to a reader thread --
is checked on any kernel."""

from __future__ import annotations

import threading
import time

import pytest

from ammr.runtime.realtime import RealtimeRunner
from support_dgram import dgram_fast_io, dgram_pair
from test_realtime import Ticker, check_plant_and_host, wait_for

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)


def _reader_threads(name: str) -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith(f"ammr-{name}-rx-")]


@pytest.mark.parametrize("inline", [True, False])
def test_two_runners_exchange_frames_in_order(inline):
    a_bus, b_bus = dgram_pair()
    a, b = Ticker("a", period_s=0.005, arb=0x100), Ticker("b", period_s=0.007, arb=0x200)
    ra = RealtimeRunner([a], {"can0": a_bus}, name="ia", inline_rx=inline, fast_io_of=dgram_fast_io)
    rb = RealtimeRunner([b], {"can0": b_bus}, name="ib", inline_rx=inline, fast_io_of=dgram_fast_io)
    with ra, rb:
        assert wait_for(lambda: len(rb.call(lambda: list(b.got))) >= 60, 10.0)
        assert wait_for(lambda: len(ra.call(lambda: list(a.got))) >= 40, 10.0)
        mode = "loop" if inline else "thread"
        assert ra.stats.buses["can0"].reader == mode and rb.stats.buses["can0"].reader == mode
        assert bool(_reader_threads("ia")) is (not inline)
        got_b = rb.call(lambda: list(b.got))
    ks = [int.from_bytes(f.data, "little") for f in got_b]
    assert ks == sorted(ks) and len(set(ks)) == len(ks)          # in order, none twice
    assert all(f.arbitration_id == 0x100 and f.channel == "can0" for f in got_b)
    assert [f.timestamp_s for f in got_b] == sorted(f.timestamp_s for f in got_b)


@pytest.mark.parametrize("inline", [True, False])
def test_the_plant_and_a_host_over_fd_buses(inline):
    # (the rate bound is loose: this checks the mode's function on a shared CI machine; the
    # rates are asserted on virtual and on vcan0)
    p, h = dgram_pair()
    check_plant_and_host(p, h, min_rate_fraction=0.3, fast_io_of=dgram_fast_io, inline_rx=inline)


def test_a_job_wakes_the_select_at_once():
    """With nothing scheduled and the loop's stop-flag check stretched to 5 s, a call() still
    runs at once: the wake socket, not a timeout, ends the select."""

    class Idle:
        name, channels = "idle", ("can0",)

        def next_wakeup_s(self):
            return float("inf")

        def poll(self, t_s):
            return []

        def on_frame(self, frame):
            pass

    bus, _peer = dgram_pair()
    run = RealtimeRunner([Idle()], {"can0": bus}, name="iw", fast_io_of=dgram_fast_io)
    run.max_wait_s = 5.0
    with run:
        time.sleep(0.2)
        waits = []
        for _ in range(20):
            t0 = time.monotonic()
            assert run.call(lambda: 7) == 7
            waits.append(time.monotonic() - t0)
        t0 = time.monotonic()
    stop_s = time.monotonic() - t0
    waits.sort()
    assert waits[len(waits) // 2] < 0.5 and stop_s < 2.0, (waits, stop_s)   # vs 5 s without the wake
    _peer.shutdown()


def test_a_failing_inline_bus_goes_to_a_reader_thread_and_frames_flow_again():
    a_bus, b_bus = dgram_pair()
    a, b = Ticker("a", period_s=0.004, arb=0x100), Ticker("b", period_s=0.004, arb=0x200)
    ra = RealtimeRunner([a], {"can0": a_bus}, name="fa", fast_io_of=dgram_fast_io)
    rb = RealtimeRunner([b], {"can0": b_bus}, name="fb", fast_io_of=dgram_fast_io)
    with ra, rb:
        assert wait_for(lambda: rb.stats.buses["can0"].rx_frames > 20, 10.0)
        assert rb.stats.buses["can0"].reader == "loop"
        b_bus.fail_next_recv = True
        assert wait_for(lambda: rb.stats.buses["can0"].reader == "thread", 5.0)
        n = rb.stats.buses["can0"].rx_frames
        assert wait_for(lambda: rb.stats.buses["can0"].rx_frames > n + 20, 10.0)   # the thread reads on
        st = rb.stats.buses["can0"]
        assert st.rx_errors == 1 and "went away" in st.last_error
        kinds = [k for _, _, k, _ in rb.bus_transitions()]
        assert kinds == ["down", "up"]
        assert _reader_threads("fb") and not _reader_threads("fa")


def test_sendmmsg_sends_a_burst_in_order_with_one_call():
    import socket

    from ammr.runtime.canbus import _SendMmsg

    mm = _SendMmsg.new()
    if mm is None:
        pytest.skip("this libc has no sendmmsg")
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        for n in (2, 7, 64, 65, 130):       # within one chunk, exactly one, across chunks
            frames = [bytes([i % 256]) * 16 for i in range(n)]
            b.setblocking(False)
            got = []
            sent = 0
            while sent < n:                   # the peer's queue holds only a few datagrams
                k = mm.send(a.fileno(), frames[sent:sent + 8])
                assert k == len(frames[sent:sent + 8])
                sent += k
                while True:
                    try:
                        got.append(b.recv(64))
                    except BlockingIOError:
                        break
            assert got == frames
    finally:
        a.close()
        b.close()
    c, d = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    d.close()
    try:
        assert mm.send(c.fileno(), [b"x" * 16, b"y" * 16]) == 0     # the first fails: nothing sent, caller retries one by one
    finally:
        c.close()


def test_two_fast_paths_sending_from_two_threads_never_mix_their_frames():
    """The plant and the bridge in one process: two runners, two loop threads, each bus with its
    own SocketcanFastIO. ctypes lets go of the GIL around the copy and the sendmmsg call, so a
    buffer shared between them sent one thread's frames on the other's socket (seen in CI as boards
    that never got the enable). Each fast path must own its buffers."""
    import socket
    import threading
    import types

    import can

    from ammr.runtime.canbus import SocketcanFastIO, _SendMmsg

    if _SendMmsg.new() is None:
        pytest.skip("this libc has no sendmmsg")
    pairs = [socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET) for _ in range(2)]
    fasts = [SocketcanFastIO(types.SimpleNamespace(socket=tx, channel=f"c{i}")) for i, (tx, _) in enumerate(pairs)]
    for _, rx in pairs:
        rx.setblocking(False)
    got: list[list[bytes]] = [[], []]
    bursts = 400

    def sender(i: int) -> None:
        fast = fasts[i]
        for k in range(bursts):
            frames = [fast.pack(0x100 + i, bytes([i, k % 256, j]) * 2) for j in range(7)]
            sent = 0
            while sent < len(frames):
                try:
                    sent += fast.send_many_packed(frames[sent:])
                except can.CanOperationError:   # one frame left and the queue full (EAGAIN): not sent
                    pass
                if sent < len(frames):       # the peer's queue is full: let the reader catch up
                    time.sleep(0.0005)

    def reader(i: int, stop: threading.Event) -> None:
        rx = pairs[i][1]
        while True:
            try:
                got[i].append(rx.recv(64))
            except BlockingIOError:
                if stop.is_set():
                    return
                time.sleep(0.0002)

    stop = threading.Event()
    readers = [threading.Thread(target=reader, args=(i, stop)) for i in range(2)]
    senders = [threading.Thread(target=sender, args=(i,)) for i in range(2)]
    for t in readers + senders:
        t.start()
    for t in senders:
        t.join(30)
    time.sleep(0.1)
    stop.set()
    for t in readers:
        t.join(5)
    for tx, rx in pairs:
        tx.close()
        rx.close()
    for i in range(2):
        ids = {int.from_bytes(f[:4], "little") for f in got[i]}
        assert ids == {0x100 + i}, (i, sorted(ids))
        assert len(got[i]) == bursts * 7
        assert all(f[8] == i for f in got[i])      # the payload is this sender's too


def test_a_polled_burst_goes_out_as_one_batch_and_a_short_batch_is_finished_frame_by_frame():
    from support_dgram import DgramFastIO

    class Burst(Ticker):
        def poll(self, t_s):
            self.k += 1
            return [Frame(0x300 + i, bytes([self.k % 256, i]), t_s, "can0") for i in range(7)]

    from ammr.protocol.frame import Frame

    a_bus, b_bus = dgram_pair()
    src, sink = Burst("src", period_s=0.01), Ticker("sink", period_s=1e9)
    DgramFastIO.bursts.clear()
    DgramFastIO.short_by = 3
    try:
        ra = RealtimeRunner([src], {"can0": a_bus}, name="ba", fast_io_of=dgram_fast_io)
        rb = RealtimeRunner([sink], {"can0": b_bus}, name="bb", fast_io_of=dgram_fast_io)
        with ra, rb:
            assert wait_for(lambda: len(rb.call(lambda: list(sink.got))) >= 70, 10.0)
            got = rb.call(lambda: list(sink.got))
            tx = ra.stats.buses["can0"].tx_frames
    finally:
        DgramFastIO.short_by = 0
    assert DgramFastIO.bursts and set(DgramFastIO.bursts) == {7}      # one batch per poll
    ids = [f.arbitration_id for f in got]
    k0 = next(i for i, f in enumerate(got) if f.arbitration_id == 0x300)
    ids = ids[k0:k0 + 70]
    assert ids == [0x300 + i for _ in range(10) for i in range(7)]     # every frame, in order
    assert tx >= 70


def test_the_fast_packer_equals_python_cans_for_every_standard_frame():
    import random

    import can
    from can.interfaces.socketcan.socketcan import build_can_frame

    from ammr.runtime.canbus import SocketcanFastIO

    io = SocketcanFastIO.__new__(SocketcanFastIO)    # no socket needed to pack
    io._build = build_can_frame
    rng = random.Random(7)
    cases = [(fid, bytes(rng.randrange(256) for _ in range(n))) for fid in (0, 1, 0x7FF) for n in range(9)]
    cases += [(rng.randrange(0x800), bytes(rng.randrange(256) for _ in range(rng.randrange(9)))) for _ in range(3000)]
    for fid, data in cases:
        assert io.pack(fid, data) == build_can_frame(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    # beyond the classic layout it is python-can's own packing
    assert io.pack(0x1234567, b"\x01") == build_can_frame(can.Message(arbitration_id=0x1234567, data=b"\x01"))


def test_a_job_runs_after_the_frames_queued_before_it():
    """A job (an API call, a control request) must see the frames that were already on the socket
    when it ran: a poll after it judges watchdogs and timeouts on them. With rx_coalesce_s longer
    than the wait the loop never wakes for the frames themselves, so only the job can bring them in."""
    import can

    class Slow:
        name, channels = "slow", ("can0",)

        def __init__(self):
            self.got = []
            self.due = 0.5

        def next_wakeup_s(self):
            return self.due

        def poll(self, t_s):
            self.due = t_s + 0.5
            return []

        def on_frame(self, frame):
            self.got.append(frame)

    bus, peer = dgram_pair()
    ep = Slow()
    run = RealtimeRunner([ep], {"can0": bus}, name="jf", fast_io_of=dgram_fast_io, rx_coalesce_s=1.0)
    with run:
        time.sleep(0.1)
        for i in range(5):
            peer.send(can.Message(arbitration_id=0x100 + i, data=b"x", is_extended_id=False))
        time.sleep(0.05)
        seen = run.call(lambda: [f.arbitration_id for f in ep.got])
    peer.shutdown()
    assert seen == [0x100 + i for i in range(5)]


def test_recvmmsg_reads_a_burst_with_the_kernels_receive_times():
    import socket
    import types

    from ammr.runtime.canbus import SocketcanFastIO, _RecvMmsg

    if _RecvMmsg.new() is None:
        pytest.skip("this libc has no recvmmsg")
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    b.setsockopt(socket.SOL_SOCKET, 35, 1)    # SO_TIMESTAMPNS, as python-can sets it on a CAN socket
    rx = SocketcanFastIO(types.SimpleNamespace(socket=b, channel="x"))
    tx = SocketcanFastIO(types.SimpleNamespace(socket=a, channel="y"))
    try:
        assert rx.drain(64) == []
        for k in range(2):     # twice: the control buffers are given their room again after a read
            t0 = time.time()
            for i in range(70):   # more than one recvmmsg's 64
                a.send(tx.pack(0x100 + i, bytes([i]) * (i % 9)))
            got = rx.drain(1000)
            t1 = time.time()
            assert [(m.arbitration_id, m.data) for m in got] == [(0x100 + i, bytes([i]) * (i % 9)) for i in range(70)]
            assert all(m.is_rx and not m.is_extended_id and not m.is_fd for m in got)
            assert all(t0 - 0.01 <= m.timestamp <= t1 + 0.01 for m in got), (t0, got[0].timestamp, t1)
            assert [m.timestamp for m in got] == sorted(m.timestamp for m in got)
    finally:
        a.close()
        b.close()
