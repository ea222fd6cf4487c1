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
