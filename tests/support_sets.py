"""The arm board's rules for joint sets, applied to the frames a listener sees (the kernel-sent
set's tests: tests/test_bcm_set.py in the kernel, tests/test_bcm_set_sim.py against a simulated
broadcast manager)."""

from __future__ import annotations

from ammr.firmware_spec import default_spec

SPEC = default_spec()
SYNC = SPEC.frame("ArmSync")
NAMES = [f"JointCommand_{j}" for j in range(1, 7)] + ["ArmSync"]
IDS = [SPEC.frame(n).frame_id for n in NAMES]


class BoardView:
    """The arm board's rules for sets, on the frames a listener sees: a sync applies the targets
    of its joints iff each has one pending with the sync's set id and alive counter."""

    def __init__(self) -> None:
        from ammr.protocol.codec import Codec

        self.codec = Codec(SPEC)
        self.pending: dict[int, tuple[int, int, tuple[float, float]]] = {}
        self.applied: list[tuple[tuple[float, float], ...]] = []   # (feed-forward, position - 0.1 j) per joint
        self.rejected = 0
        self.order_errors = 0
        self.counters: dict[int, list[int]] = {i: [] for i in IDS}
        self._last_id: int | None = None
        self.sync_ids: list[int] = []

    def feed(self, fid: int, data: bytes) -> None:
        self.codec.reset_e2e(NAMES)
        msg = self.codec.decode(fid, data)
        ctr = data[1] & 0x0F
        self.counters[fid].append(ctr)
        if self._last_id is not None and IDS.index(fid) != (IDS.index(self._last_id) + 1) % len(IDS):
            self.order_errors += 1
        self._last_id = fid
        if fid != SYNC.frame_id:
            # what names the command a target came from: its feed-forward and its position less
            # the joint's offset (the tests' commands put joint j at 0.1 j + a common value)
            self.pending[msg.joint] = (msg.set_id, ctr, (msg.velocity_ff_rad_s,
                                                         round(msg.position_rad - 0.1 * msg.joint, 5)))
            return
        got = [self.pending.get(j) for j in range(1, 7)]
        if all(g is not None and g[0] == msg.set_id and g[1] == ctr for g in got):
            self.applied.append(tuple(g[2] for g in got))   # type: ignore[index]
        else:
            self.rejected += 1
        self.sync_ids.append(msg.set_id)
        self.pending = {j: p for j, p in self.pending.items() if p[0] != msg.set_id}


def torn(applied: list[tuple[tuple[float, float], ...]]) -> list[tuple[tuple[float, float], ...]]:
    """The applied sets whose targets came from more than one command."""
    return [a for a in applied if len({v for v, _ in a}) > 1 or max(r for _, r in a) - min(r for _, r in a) > 1e-5]
