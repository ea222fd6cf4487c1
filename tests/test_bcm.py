"""Kernel-timed cyclic transmission (SocketCAN broadcast manager) and its dead man's handle.

On a kernel with AF_CAN and vcan0 (the project's user-mode kernel in CI): the bridge's
WheelCommand and host heartbeat are sent by the kernel from a ring of 15 frames (alive counter
0..14 with their CRCs); a listener sees the counter advance by one every period, never
repeat; the boards accept every frame. A bridge that is stopped (SIGSTOP) or killed (SIGKILL)
while driving does not keep the robot moving on a kernel timer: the frames end within the
renewal count, the wheel board's watchdog fires within its deadline and the wheels stop.
"""

from __future__ import annotations

import signal
import textwrap
import time

import can
import pytest

from ammr.firmware_spec import default_spec
from ammr.runtime.canbus import close_bus, open_bus

from support_bcm import VCAN, check_signal_ends_the_cycle, listen as _listen

pytestmark = [pytest.mark.socketcan, pytest.mark.usefixtures("no_leaks")]

SPEC = default_spec()
WHEEL = SPEC.frame("WheelCommand")
HB = SPEC.frame("Heartbeat_Host")
MOD = SPEC.e2e.counter_modulus   # E2E Profile 1: counters 0..14


def _offer_for(cyc, listener: can.BusABC, data: bytes | None, seconds: float) -> list[can.Message]:
    """Be the core for ``seconds``: offer ``data`` (None: nothing) on the frame's schedule, as the
    bridge core's poll does (fixed due times, not "a period after the last offer", which drifts
    by the loop's latency every time), tick the renewals, and return the WheelCommands the
    listener got -- everything queued by the end, not only what a busy loop found time to read."""
    got: list[can.Message] = []
    t0 = time.monotonic()
    t_end, due = t0 + seconds, t0
    while (now := time.monotonic()) < t_end:
        if data is not None and now >= due:
            cyc.offer(WHEEL.frame_id, data, now)
            due += WHEEL.period_s
            if due <= now:      # (behind: the next due time after now, no burst -- like clock.Ticker)
                due += WHEEL.period_s * (int((now - due) / WHEEL.period_s) + 1)
        cyc.tick(now)
        m = listener.recv(max(0.0, min(due, t_end) - time.monotonic()) if data is not None else 0.005)
        if m is not None and m.arbitration_id == WHEEL.frame_id:
            got.append(m)
    while (m := listener.recv(0)) is not None:
        if m.arbitration_id == WHEEL.frame_id:
            got.append(m)
    return got


def _ring(spec_frame, speed: float) -> list[bytes]:
    from ammr.bridge.runtime import kernel_cyclic_frames

    cf = kernel_cyclic_frames(SPEC)["can0"][spec_frame.frame_id]
    from ammr.protocol.codec import Codec
    from ammr.protocol.messages import WheelCommand

    _, data = Codec(SPEC).encode(WheelCommand(speed, -speed, speed, -speed))
    return list(cf.ring(data))


def test_the_kernel_sends_the_ring_counter_by_counter_while_renewed():
    from ammr.runtime.bcm import KernelCyclicTx

    sender, listener = open_bus(VCAN), open_bus(VCAN)
    cyc = None
    try:
        from dataclasses import replace

        from ammr.bridge.runtime import kernel_cyclic_frames

        spec_cf = kernel_cyclic_frames(SPEC)["can0"][WHEEL.frame_id]
        cf = replace(spec_cf, ring=lambda data: _ring(WHEEL, 1.0))
        cyc = KernelCyclicTx(sender, {WHEEL.frame_id: cf})
        seen = [(m.timestamp, bytes(m.data)) for m in _offer_for(cyc, listener, _ring(WHEEL, 1.0)[0], 1.0)]
        # ~100 at 10 ms; a user-mode kernel's timer fires late when the host is busy (one
        # virtual CPU): at least 45, and never a lapse while the core offers on time
        assert len(seen) >= 45 and cyc.lapses == 0, (len(seen), cyc.lapses, cyc.stats())
        counters = [d[1] & 0x0F for _, d in seen]
        assert {(b - a) % MOD for a, b in zip(counters, counters[1:])} == {1}   # never repeats, never jumps
        ring = _ring(WHEEL, 1.0)
        assert all(d == ring[d[1] & 0x0F] for _, d in seen)                      # precomputed CRCs
        # A new command replaces the ring: the counter goes on where it was.
        new = _ring(WHEEL, -2.0)
        cyc.frames[WHEEL.frame_id] = replace(cf, ring=lambda data: new)
        last = counters[-1]
        after = [bytes(m.data) for m in _offer_for(cyc, listener, new[0], 0.3)]
        assert after and after[-1] == new[after[-1][1] & 0x0F]
        c2 = [last] + [d[1] & 0x0F for d in after]
        assert all((b - a) % MOD in (1, 2) for a, b in zip(c2, c2[1:]))
        # Not renewed: the kernel sends at most `count` more frames and stops (the dead man's handle).
        time.sleep(0.1)
        while listener.recv(0) is not None:
            pass
        assert listener.recv(0.3) is None
    finally:
        if cyc is not None:
            cyc.close()
        close_bus(sender)
        close_bus(listener)


def test_the_bridge_hands_its_heartbeat_to_the_kernel():
    from ammr.bridge.runtime import Bridge

    listener = open_bus(VCAN)
    try:
        with Bridge.from_config("socketcan", "vcan0") as bridge:
            st = bridge.status().buses["can0"]
            assert f"0x{WHEEL.frame_id:03X}" in st.kernel_cyclic and f"0x{HB.frame_id:03X}" in st.kernel_cyclic
            seen = _listen(listener, 1.2, {HB.frame_id})
        counters = [d[1] & 0x0F for _, _, d in seen]
        assert len(counters) >= 8 and {(b - a) % MOD for a, b in zip(counters, counters[1:])} == {1}
    finally:
        close_bus(listener)


CHILD = textwrap.dedent("""
    import sys, time
    from ammr.firmware_spec import default_spec
    from ammr.runtime.bcm import CyclicFrame, KernelCyclicTx
    from ammr.runtime.canbus import BusConfig, open_bus
    from ammr.bridge.runtime import kernel_cyclic_frames
    from ammr.protocol.codec import Codec
    from ammr.protocol.messages import WheelCommand
    spec = default_spec()
    f = spec.frame("WheelCommand")
    cf = kernel_cyclic_frames(spec)["can0"][f.frame_id]
    bus = open_bus(BusConfig("socketcan", "vcan0"))
    cyc = KernelCyclicTx(bus, {f.frame_id: cf})
    data = Codec(spec).encode(WheelCommand(3.0, 3.0, 3.0, 3.0))[1]
    cyc.offer(f.frame_id, data)
    print("driving", cf.count, flush=True)
    t_offer = time.monotonic()
    while True:                      # the bridge's loop: the core's frame every period, renewals
        if time.monotonic() - t_offer >= f.period_s:
            cyc.offer(f.frame_id, data)
            t_offer = time.monotonic()
        cyc.tick()
        time.sleep(0.001)
""")


@pytest.mark.parametrize("sig", [signal.SIGSTOP, signal.SIGKILL], ids=["SIGSTOP", "SIGKILL"])
def test_a_stopped_or_killed_sender_does_not_keep_the_robot_moving(sig, tmp_path):
    """The kernel keeps sending while the process renews; SIGSTOP: at most ``count`` frames more
    (within the wheel board's 50 ms watchdog), SIGKILL: none (the socket is closed)."""
    check_signal_ends_the_cycle(CHILD, tmp_path, sig, WHEEL)


def test_the_kernel_falls_silent_when_the_core_stops_sending_and_resumes_when_it_starts_again():
    """The loop keeps ticking but the core no longer produces the frame (the base disabled, an
    e-stop, its board lost): no renewal, so the kernel sends at most ``count`` more frames; the
    same command offered again restarts the cycle."""
    from ammr.runtime.bcm import KernelCyclicTx
    from ammr.bridge.runtime import kernel_cyclic_frames

    sender, listener = open_bus(VCAN), open_bus(VCAN)
    cf = kernel_cyclic_frames(SPEC)["can0"][WHEEL.frame_id]
    data = _ring(WHEEL, 2.0)[0]
    cyc = KernelCyclicTx(sender, {WHEEL.frame_id: cf})
    try:
        def run(seconds: float, offering: bool) -> list[float]:
            return [m.timestamp for m in _offer_for(cyc, listener, data if offering else None, seconds)]

        assert len(run(0.5, offering=True)) >= 25
        t_stop_wall = time.time()     # (frame timestamps are the kernel's, in wall-clock time)
        after = run(0.5, offering=False)
        # renewals stop a count after the last offer; then at most count frames (+1 in flight)
        assert len(after) <= 2 * cf.count + 2, len(after)
        assert not after or after[-1] - t_stop_wall <= 2 * cf.count * WHEEL.period_s + 0.05
        assert cyc.lapses == 1
        assert len(run(0.4, offering=True)) >= 15       # the same command again: the cycle restarts
    finally:
        cyc.close()
        close_bus(sender)
        close_bus(listener)

