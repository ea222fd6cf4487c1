"""The rings the kernel's broadcast manager sends (bridge.runtime.kernel_cyclic_frames), checked
without a kernel: every frame of every ring decodes, as that frame, to the command it was built
from, with the alive counters 0..15 in order; the dead man's count stays within the receivers'
timeout; and the command key ignores the E2E fields only."""

from __future__ import annotations

import random

import pytest

from ammr.bridge.runtime import kernel_cyclic_frames
from ammr.protocol.codec import Codec
from ammr.protocol.messages import Heartbeat, NodeState, WheelCommand


def test_every_ring_is_its_own_frame_counter_by_counter(spec):
    rng = random.Random(5)
    cyc = kernel_cyclic_frames(spec, sets=())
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
    kc._seen, kc._member, kc._tasks = {}, {}, {}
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


def test_the_joint_set_ring_is_the_contract_sequence_with_the_core_set_live_and_its_tangent_after(spec):
    """The arm's set ring (one BCM operation): every slot's seven frames decode in order for a
    receiver with the board's E2E checks, carry one (counter, set id) label, each one more than
    the last; the live slot is the core's set; the others hold what the board would extrapolate
    to in one period, with no feed-forward; a spoiled sync matches no target of its set."""
    from ammr.protocol.messages import ArmSync, JointCommand

    rng = random.Random(7)
    sync = spec.frame("ArmSync")
    cs = kernel_cyclic_frames(spec)["can0"][sync.frame_id]
    ids = [spec.frame(f"JointCommand_{j}").frame_id for j in range(1, 7)] + [sync.frame_id]
    assert list(cs.frame_ids) == ids and cs.slots == spec.e2e.counter_modulus
    assert cs.count * cs.period_s <= sync.timeout_s - sync.period_s + 1e-9
    enc = Codec(spec)
    for _ in range(30):
        q = [round(rng.uniform(-3, 3), 3) for _ in range(6)]
        v = [round(rng.uniform(-2, 2), 2) for _ in range(6)]
        c0, sid0, live = rng.randrange(15), rng.randrange(16), rng.randrange(15)
        datas = [enc.encode(JointCommand(j + 1, sid0, q[j], v[j]), counter=c0)[1] for j in range(6)]
        datas.append(enc.encode(ArmSync(sid0, 63), counter=c0)[1])
        assert cs.label(datas) == (c0, sid0)
        labels = [((c0 + k) % 15, (sid0 + k) % 16) for k in range(15)]
        ring = cs.ring(datas, labels, live)
        assert len(ring) == 7 * 15
        board = Codec(spec)
        order = [(live + k) % 15 for k in range(15)]        # as the kernel sends it from the live slot
        for k in order:
            msgs = [board.decode(ids[i], ring[7 * k + i]) for i in range(7)]
            ctr, set_id = labels[k]
            assert all(ring[7 * k + i][1] & 0x0F == ctr for i in range(7))
            assert {m.set_id for m in msgs} == {set_id} and msgs[-1].joint_mask == 63
            held = k != live
            for j, m in enumerate(msgs[:-1]):
                assert m.velocity_ff_rad_s == pytest.approx(0.0 if held else v[j], abs=1e-3)
                ahead = cs.period_s if held else 0.0
                assert m.position_rad == pytest.approx(max(-6.3, min(6.3, q[j] + v[j] * ahead)), abs=1e-3)
        spoiled = board.decode(sync.frame_id, cs.poisoned(ring[7 * live + 6]))
        assert spoiled.set_id != labels[live][1]
        assert all((spoiled.set_id - labels[(live - d) % 15][1]) % 16 != 0 for d in range(7))
        # the command key: the positions and feed-forwards, not the labels
        relabelled = [enc.encode(JointCommand(j + 1, (sid0 + 3) % 16, q[j], v[j]), counter=(c0 + 5) % 15)[1]
                      for j in range(6)] + [enc.encode(ArmSync((sid0 + 3) % 16, 63), counter=(c0 + 5) % 15)[1]]
        assert cs.command(relabelled) == cs.command(datas)
