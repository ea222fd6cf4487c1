"""The rings the kernel's broadcast manager sends (bridge.runtime.kernel_cyclic_frames), checked
without a kernel: every frame of every ring decodes, as that frame, to the command it was built
from, with the alive counters 0..15 in order; the dead man's count stays within the receivers'
timeout; and the command key ignores the E2E fields only."""

from __future__ import annotations

import random

from ammr.bridge.runtime import kernel_cyclic_frames
from ammr.protocol.codec import Codec
from ammr.protocol.messages import Heartbeat, NodeState, WheelCommand


def test_every_ring_is_its_own_frame_counter_by_counter(spec):
    rng = random.Random(5)
    cyc = kernel_cyclic_frames(spec)
    enc = Codec(spec)
    samples = {spec.frame("WheelCommand").frame_id: lambda: WheelCommand(*(round(rng.uniform(-30, 30), 2)
                                                                               for _ in range(4))),
               spec.frame("Heartbeat_Host").frame_id: lambda: Heartbeat(0, NodeState.OPERATIONAL,
                                                                        round(rng.uniform(0, 1e5), 3), 0, 0)}
    for bus, frames in cyc.items():
        assert set(frames) == set(samples), bus
        for fid, cf in frames.items():
            f = spec.by_id[fid]
            assert cf.count >= 2 and cf.count * cf.period_s <= f.timeout_s - f.period_s + 1e-9
            for _ in range(20):
                msg = samples[fid]()
                data = enc.encode(msg)[1]
                ring = cf.ring(data)
                assert len(ring) == spec.e2e.counter_modulus
                expected = Codec(spec).decode(fid, data)
                listener = Codec(spec)          # a receiver that sees the ring in order: CRC and sequence
                for i, frame in enumerate(ring):
                    assert frame[1] & 0x0F == i
                    assert listener.decode(fid, frame) == expected
                    assert cf.command(frame) == cf.command(data)
                other = samples[fid]()
                if other != msg:
                    assert cf.command(enc.encode(other)[1]) != cf.command(data)


def test_a_cycle_the_kernel_stopped_sending_counts_as_stalled_only_while_it_is_renewed():
    """The kernel's count cannot tell a stopped timer (a renewal after the last frame sets the count
    but not the timer): what comes back on the bus can. No frame for 2.5 periods while renewing ->
    stalled; never before the ID was seen at all, nor right after a (re)start."""
    import types

    from ammr.runtime.bcm import KernelCyclicTx

    kc = KernelCyclicTx.__new__(KernelCyclicTx)
    kc._seen = {}
    task = types.SimpleNamespace(period_s=0.01, started_at=0.0, renewed_at=0.0)
    assert not kc._stalled(0x220, task, 1.0)           # never seen: a filter may hide our frames
    kc.seen(0x220, 1.00)
    task.renewed_at = 1.02
    assert not kc._stalled(0x220, task, 1.02)          # 20 ms: two periods, not yet
    assert kc._stalled(0x220, task, 1.03)              # 30 ms without a frame while renewing
    task.started_at = 1.025
    assert not kc._stalled(0x220, task, 1.03)          # just restarted: its first frame is due
    task.started_at, task.renewed_at = 0.0, 0.9
    assert not kc._stalled(0x220, task, 1.03)          # not renewed lately: TX_READ decides (count 0)
