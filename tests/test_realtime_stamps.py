"""The realtime runner's side of the kernel arm set's in-kernel failures (2026-12-17): what the
frames of one poll and the kernel receive stamps look like to a board. Host-runnable (no bus
opened: the runner's methods on a port of their own)."""

from __future__ import annotations

import time

import pytest

from ammr.protocol.frame import Frame
from ammr.runtime.canbus import RxFrame
from ammr.runtime.realtime import RealtimeRunner
from support_dgram import dgram_fast_io, dgram_pair
from test_realtime import Ticker


@pytest.fixture
def runner():
    a_bus, _b = dgram_pair()
    r = RealtimeRunner([Ticker("src", period_s=1e9)], {"can0": a_bus}, name="stamps", fast_io_of=dgram_fast_io)
    r._t0 = 0.0
    yield r
    a_bus.shutdown()
    _b.shutdown()


class _Drain:
    def __init__(self, msgs):
        self.msgs = msgs

    def drain(self, n):
        out, self.msgs = self.msgs, []
        return out


def test_a_frame_that_arrived_after_the_loops_clock_read_keeps_its_kernel_stamp(runner, monkeypatch):
    """The loop reads its clock, is preempted (milliseconds in the user-mode kernel), then drains
    the socket: frames that arrived meanwhile carry kernel stamps later than that read. Clamped to
    it they were stamped up to the preemption before they arrived -- and the arm board's freshness
    rule (behaviour.toml e2e_freshness) rejected the next JointCommand/ArmSync of an ID as "sooner
    than the sender's schedule allows": a sync reject the bridge had not caused. Now the clock is
    read again and the stamps kept (never later than now)."""
    port = runner._ports["can0"]
    port.state = "open"
    now = [1000.0]
    runner._clock = lambda: now[0]
    runner._mono = True
    runner._t0 = 0.0
    shift = 1000.0 - time.time()
    runner._rt_shift, runner._rt_shift_at = shift, 1000.0
    t_read = 1000.0                     # the loop's clock read, before the preemption
    real = [t_read - shift + dt for dt in (-0.001, 0.002, 0.004, 0.006)]   # kernel stamps (CLOCK_REALTIME)
    port.fast = _Drain([RxFrame(0x244, bytes(8), True, False, r) for r in real])
    now[0] = t_read + 0.007             # ... drained 7 ms later
    runner._t_wait = t_read
    out: list[Frame] = []
    runner._read_inline(port, out, t_read)
    got = [f.timestamp_s for f in out]
    assert got == pytest.approx([t_read - 0.001, t_read + 0.002, t_read + 0.004, t_read + 0.006], abs=1e-6)
    assert runner._t_wait == pytest.approx(t_read + 0.007)   # the iteration's time is not before its frames
    # and never later than now
    port.fast = _Drain([RxFrame(0x244, bytes(8), True, False, t_read - shift + 0.02)])
    out.clear()
    runner._read_inline(port, out, t_read)
    assert out[0].timestamp_s == pytest.approx(now[0])


def test_the_clock_offset_is_read_from_the_tightest_bracketed_pair(runner, monkeypatch):
    """One read of each clock, preempted in between, set every receive stamp off by the
    preemption until the next re-read (half a second)."""
    mono = iter([10.0, 10.0, 10.0])
    reals = iter([100.0, 100.005, 100.020, 100.020001, 100.030, 100.031])   # the first and last pairs preempted
    runner._clock = lambda: next(mono)
    runner._t0 = 0.0
    monkeypatch.setattr("ammr.runtime.realtime.time.time", lambda: next(reals))
    assert runner.realtime_shift_s() == pytest.approx(10.0 - 100.0200005, abs=1e-9)


class _Kcyc:
    """A KernelCyclicTx that only says when the kernel got a frame (it sends at once)."""

    def __init__(self, sent):
        self.ids = frozenset({0x246})
        self.sent = sent

    def offer(self, fid, data, now=None):
        self.sent.append(("kernel", fid))


def test_the_frames_a_poll_queued_before_a_kernel_sent_one_go_out_first(runner):
    """The kernel sends an offered frame at once; the poll's burst went out after the poll. An
    enable (ModeRequest) queued before the arm's first set then reached the board after the set's
    first members, which it refused while pre-operational: a sync reject the task had not caused."""
    port = runner._ports["can0"]
    order: list = []
    port.kcyc = _Kcyc(order)

    class _Fast:
        def pack(self, fid, data):
            return fid

        def send_many_packed(self, packed):
            order.extend(("burst", fid) for fid in packed)
            return len(packed)

    port.fast, port.bus = _Fast(), object()
    src = runner.endpoints[0]
    runner._batch = {}
    for fid in (0x100, 0x246, 0x101):
        runner._send(src, Frame(fid, bytes(8), 0.0, "can0"), 0.0)
    runner._flush_batch()
    assert order == [("burst", 0x100), ("kernel", 0x246), ("burst", 0x101)]
