"""The arm's joint set (JointCommand_1..6 + ArmSync) sent by the kernel's broadcast manager.

On a kernel with AF_CAN and vcan0 (the project's user-mode kernel in CI): one BCM operation sends
the set's ring, a frame every period / 7, in order; every set carries one alive counter and one
set id in its seven frames, each ID's counter advances by one per set; a command that changes
every period (a moving arm) is never applied torn -- a listener that judges the sets as the arm
board does (plant_models/firmware/arm.py) finds every applied set's seven frames from one command
of the core; a stopped or killed sender ends the cycle within the board's command timeout.
"""

from __future__ import annotations

import signal
import textwrap
import time

import can
import pytest

from ammr.runtime.canbus import close_bus, open_bus

pytestmark = [pytest.mark.socketcan, pytest.mark.usefixtures("no_leaks")]

from support_bcm import VCAN, check_signal_ends_the_cycle
from support_sets import IDS, NAMES, SPEC, SYNC, BoardView, torn

MOD = SPEC.e2e.counter_modulus


def _set_frames(codec, i: int, set_id: int, counter: int) -> list[bytes]:
    """Command ``i`` as the core polls it: the velocity feed-forward names the command (the
    ring's extrapolation keeps it), the positions move with ``i``."""
    from ammr.protocol.messages import ArmSync, JointCommand

    v = 0.1 + 0.001 * (i % 900)
    out = [codec.encode(JointCommand(j, set_id, 0.1 * j + 0.004 * i, v), counter=counter)[1] for j in range(1, 7)]
    return out + [codec.encode(ArmSync(set_id, 63), counter=counter)[1]]


def _drive(cyc, listener: can.BusABC, seconds: float, moving: bool, view: BoardView, first: int = 0) -> int:
    """Be the core: a set every period (a new command each time if ``moving``), renewals; the
    listener's frames into ``view``. Returns the next command number."""
    from ammr.protocol.codec import Codec

    codec = Codec(SPEC)
    i, sid, ctr = first, 0, 0
    t_end = time.monotonic() + seconds
    due = time.monotonic()
    def read(m) -> None:
        while m is not None:
            if m.arbitration_id in IDS:
                cyc.seen(m.arbitration_id, m.timestamp - time.time() + time.monotonic(), bytes(m.data))
                view.feed(m.arbitration_id, bytes(m.data))
            m = listener.recv(0)

    while (now := time.monotonic()) < t_end:
        read(listener.recv(0))     # the runner's order: what is on the socket first, then the core, then the tick
        if now >= due:
            frames = _set_frames(codec, i, sid, ctr)
            for fid, data in zip(IDS, frames):
                cyc.offer(fid, data, now)
            i += 1 if moving else 0
            sid, ctr = (sid + 1) % 16, (ctr + 1) % MOD
            due += SYNC.period_s
            if due <= now:
                due += SYNC.period_s * (int((now - due) / SYNC.period_s) + 1)
        cyc.tick(now)
        read(listener.recv(max(0.0, min(due, t_end) - time.monotonic())))
    return i


def _ring_of(spec):
    from ammr.bridge.runtime import kernel_cyclic_frames

    return kernel_cyclic_frames(spec)["can0"][SYNC.frame_id]


def test_the_kernel_sends_the_joint_set_in_order_and_never_applies_one_torn():
    from ammr.runtime.bcm import KernelCyclicTx

    sender, listener = open_bus(VCAN), open_bus(VCAN)
    cs = _ring_of(SPEC)
    cyc = KernelCyclicTx(sender, {SYNC.frame_id: cs})
    view = BoardView()
    try:
        # An arm that moves: a new command every period for 1.5 s, then one that holds.
        n = _drive(cyc, listener, 1.5, True, view)
        _drive(cyc, listener, 0.5, False, view, first=n)
        task_stats = cyc.stats()[SYNC.frame_id]
        task = cyc._tasks[SYNC.frame_id]
        spoiled, restarts = task.spoiled, task.restarts
        print(f"sets {len(view.applied)} applied, {view.rejected} rejected; task {task_stats}, spoiled {spoiled}, "
              f"kept {task.kept}, stalls {cyc.stalls}, lapses {cyc.lapses}")
    finally:
        cyc.close()
        close_bus(sender)
        close_bus(listener)
    sets = len(view.applied) + view.rejected
    # ~250 sets at 8 ms; a user-mode kernel's timers fire late when the host is busy
    assert sets >= 100, (sets, task_stats)
    # JC1..JC6, ArmSync, JC1, ... always (a restart begins at JC1: it may cut a set short)
    assert view.order_errors <= restarts, (view.order_errors, restarts, cyc.stalls, task_stats)
    # Every applied set is one command of the core: its seven frames carry one feed-forward.
    assert not torn(view.applied), torn(view.applied)[:3]
    # The moving arm's commands do get through (each set of a command later than the last).
    commands = [round((a[0][0] - 0.1) / 0.001) for a in view.applied if a[0][0] != 0.0]
    assert len(set(commands)) >= 50 and commands == sorted(commands), commands[:40]
    # Each ID's alive counter advances by one per set, or skips no more than the profile allows.
    for fid, ctrs in view.counters.items():
        steps = {(b - a) % MOD for a, b in zip(ctrs, ctrs[1:])}
        assert steps <= set(range(1, SPEC.frame(NAMES[IDS.index(fid)]).e2e_max_delta + 1)), (hex(fid), steps)
    # The contract's sequence: each sync's set id one more than the last, but where the task
    # spoiled a set (an update that may have landed late: rejected whole, never applied torn).
    steps = [(b - a) % 16 for a, b in zip(view.sync_ids, view.sync_ids[1:])]
    assert sum(s != 1 for s in steps) <= 2 * (spoiled + restarts), (steps, spoiled, restarts)
    assert view.rejected <= spoiled and spoiled <= max(2, sets // 20), (view.rejected, spoiled, sets, task_stats)


CHILD = textwrap.dedent("""
    import sys, time
    from ammr.firmware_spec import default_spec
    from ammr.runtime.bcm import KernelCyclicTx
    from ammr.runtime.canbus import BusConfig, open_bus
    from ammr.bridge.runtime import kernel_cyclic_frames
    from ammr.protocol.codec import Codec
    from ammr.protocol.messages import ArmSync, JointCommand
    spec = default_spec()
    sync = spec.frame("ArmSync")
    cs = kernel_cyclic_frames(spec)["can0"][sync.frame_id]
    codec = Codec(spec)
    bus = open_bus(BusConfig("socketcan", "vcan0"))
    cyc = KernelCyclicTx(bus, {sync.frame_id: cs})
    print("driving", cs.count, flush=True)
    i = 0
    t_offer = -1.0
    while True:                      # the bridge's loop: a moving arm's set every period, renewals
        if time.monotonic() - t_offer >= sync.period_s:
            t_offer = time.monotonic()
            for fid, data in zip(cs.frame_ids, [codec.encode(JointCommand(j, i % 16, 0.001 * i, 0.1), counter=i % 15)[1]
                                               for j in range(1, 7)] + [codec.encode(ArmSync(i % 16, 63), counter=i % 15)[1]]):
                cyc.offer(fid, data, t_offer)
            i += 1
        cyc.tick()
        time.sleep(0.001)
""")


@pytest.mark.parametrize("sig", [signal.SIGSTOP, signal.SIGKILL], ids=["SIGSTOP", "SIGKILL"])
def test_a_stopped_or_killed_sender_does_not_keep_the_arm_moving(sig, tmp_path):
    """SIGSTOP: at most ``count`` more sets (the arm board's watchdog still fires within two of
    its timeouts of the stop); SIGKILL: none once the process is gone (the socket closes, the
    operation with it)."""
    check_signal_ends_the_cycle(CHILD, tmp_path, sig, SYNC)


def test_the_bridge_hands_the_joint_set_to_the_kernel():
    from ammr.bridge.runtime import Bridge

    with Bridge.from_config("socketcan", "vcan0") as bridge:      # by default: the kernel sends the set
        st = bridge.status().buses["can0"]
        assert all(f"0x{i:03X}" in st.kernel_cyclic for i in IDS), st.kernel_cyclic
    with Bridge.from_config("socketcan", "vcan0", kernel_arm_set=False) as bridge:   # the loop sends it
        st = bridge.status().buses["can0"]
        assert not any(f"0x{i:03X}" in st.kernel_cyclic for i in IDS), st.kernel_cyclic
