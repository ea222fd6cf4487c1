"""The arm set's BCM operation (runtime.bcm.KernelCyclicSetTask) against a simulated broadcast
manager that does what Linux 6.1's does at its worst: a TX_SETUP into a running operation copies
the array frame by frame while the timer fires in between, the timer re-arms from when it fired
(so it is only ever late, by a random amount), a system call takes a random while (now and then
milliseconds), and the loop that updates the set is late by random amounts. Seeded sweeps, no
kernel needed. What must hold for every seed: no set the board applies mixes two commands; every
rejected set is one the task spoiled itself; the counters and set ids keep the contract's
sequence except where the task spoiled or restarted.
"""

from __future__ import annotations

import bisect
import ctypes
import math
import random
import struct

import pytest

from ammr.protocol.codec import Codec
from support_sets import IDS, NAMES

from can.interfaces.socketcan import constants
from can.interfaces.socketcan.socketcan import BcmMsgHead


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class SimBcm:
    """One BCM TX operation, as a socket the task writes to (``send``/``recv``)."""

    _TX_STATUS = 8

    def __init__(self, clock: Clock, rng: random.Random, syscall_s, copy_s, timer_late_s) -> None:
        self.clock, self.rng = clock, rng
        self.syscall_s, self.copy_s, self.timer_late_s = syscall_s, copy_s, timer_late_s
        self.frames_abs = 0      # frames sent since the operation was created (/proc/net/can-bcm "# sent")
        self.frames: list[tuple[int, bytes]] = []
        self.cur = 0
        self.count = 0
        self.ival = 0.0
        self.next_t = math.inf
        self.sent: list[tuple[float, int, bytes]] = []
        self._reply: bytes | None = None

    # the timer
    def run_until(self, t: float) -> None:
        while self.next_t <= t:
            self._fire(self.next_t)

    def _fire(self, t: float) -> None:
        self._tx(t)
        if self.count > 0:
            self.count -= 1
        if self.count > 0:
            self.next_t = t + self.ival + self.timer_late_s(self.rng)   # re-armed from now (bcm_tx_set_expiry)
        else:
            self.next_t = math.inf

    def _tx(self, t: float) -> None:
        fid, data = self.frames[self.cur]
        self.sent.append((t, fid, data))
        self.frames_abs += 1
        self.cur = (self.cur + 1) % len(self.frames)

    def _advance(self, dt: float) -> None:
        self.run_until(self.clock.t + dt)
        self.clock.t += dt

    # the socket
    def send(self, data: bytes) -> int:
        size = ctypes.sizeof(BcmMsgHead)
        head = BcmMsgHead.from_buffer_copy(data[:size])
        self._advance(self.syscall_s(self.rng) / 2)     # into the kernel
        if head.opcode == constants.CAN_BCM_TX_READ:
            # the operation's count whether its timer runs or not, as Linux: after a renewal that
            # landed just after the last frame, the full count of a stopped cycle (an earlier
            # simulator read 0 there, which the kernel never does)
            self._reply = bytes(BcmMsgHead(opcode=self._TX_STATUS, count=self.count))
        elif head.opcode == constants.CAN_BCM_TX_DELETE:
            self.next_t = math.inf
        elif head.opcode == constants.CAN_BCM_TX_SETUP:
            body = data[size:]
            new = [struct.unpack_from("=IB3x8s", body, 16 * i) for i in range(head.nframes)]
            new_frames = [(fid, bytes(d[:n])) for fid, n, d in new]
            if not self.frames:
                self.frames = new_frames
            else:
                assert len(new_frames) == len(self.frames)
                for i, f in enumerate(new_frames):     # frame by frame, the timer free to fire
                    self.frames[i] = f
                    self._advance(self.copy_s(self.rng))
            if head.flags & constants.TX_RESET_MULTI_IDX:
                self.cur = 0
            if head.flags & constants.SETTIMER:
                self.count = head.count
                self.ival = head.ival1_tv_sec + head.ival1_tv_usec * 1e-6
            if head.flags & constants.STARTTIMER:
                self._tx(self.clock.t)                  # TX_ANNOUNCE: one at once, counted
                self.count -= 1
                self.next_t = self.clock.t + self.ival if self.count > 0 else math.inf
        self._advance(self.syscall_s(self.rng) / 2)     # back out
        return len(data)

    def recv(self, n: int, flags: int = 0) -> bytes:
        reply, self._reply = self._reply, None
        if reply is None:
            raise BlockingIOError
        return reply


def _moving_set(codec, i: int) -> list[bytes]:
    """The core's set number ``i`` of a moving arm: its feed-forward names the command, the
    positions move with ``i``; set id and counter from ``i``."""
    from ammr.protocol.messages import ArmSync, JointCommand

    v = 0.1 + 0.001 * (i % 900)
    out = [codec.encode(JointCommand(j, i % 16, 0.1 * j + 0.004 * (i % 900), v), counter=i % 15)[1]
           for j in range(1, 7)]
    return out + [codec.encode(ArmSync(i % 16, 63), counter=i % 15)[1]]


def _offer_when_due(cyc, codec, t: float, due: float, i: int, period_s: float) -> tuple[float, int]:
    """The core's next set of a moving arm offered at its period (a late loop skips the missed ones)."""
    if t >= due:
        i += 1
        for fid, data in zip(IDS, _moving_set(codec, i)):
            cyc.offer(fid, data, t)
        due += period_s
        if due <= t:
            due += period_s * (int((t - due) / period_s) + 1)
    return due, i


def _sequence_errors(view, spec) -> dict[int, list[int]]:
    """Per ID, the counter steps the board counts as sequence errors (outside 1..max delta)."""
    mod = spec.e2e.counter_modulus
    out = {}
    for fid, ctrs in view.counters.items():
        max_delta = spec.frame(NAMES[IDS.index(fid)]).e2e_max_delta
        steps = [(b - a) % mod for a, b in zip(ctrs, ctrs[1:])]
        out[fid] = [st for st in steps if not 1 <= st <= max_delta]
    return out


class _Loopback:
    """The loop's reads of the kernel's frames coming back: up to a horizon, stamped a little late."""

    def __init__(self, sim, cyc, rng) -> None:
        self.sim, self.cyc, self.rng, self.n_seen = sim, cyc, rng, 0

    def read(self, horizon: float) -> None:
        sent = self.sim.sent
        while self.n_seen < len(sent) and sent[self.n_seen][0] + 0.3e-3 <= horizon:
            t, fid, data = sent[self.n_seen]
            self.cyc.seen(fid, t + self.rng.uniform(0.05e-3, 0.3e-3), data)
            self.n_seen += 1


def _arm_set_on_sim(spec, monkeypatch, seed: int):
    """The Bridge's kernel arm set (``KernelCyclicTx``, ArmSync's set) over a :class:`SimBcm` on a
    fake clock: ``(rng, clock, sim, sync, cyc, codec)``."""
    import can.interfaces.socketcan.socketcan as sc

    import ammr.runtime.bcm as bcm
    from ammr.bridge.runtime import kernel_cyclic_frames

    rng, syscall_s, copy_s, timer_late_s, _ = _scenario(seed)
    clock = Clock()
    monkeypatch.setattr(bcm.time, "monotonic", clock)
    sim = SimBcm(clock, rng, syscall_s, copy_s, timer_late_s)
    monkeypatch.setattr(sc, "create_bcm_socket", lambda channel: sim)
    sync = spec.frame("ArmSync")
    cyc = bcm.KernelCyclicTx(_Bus(), {sync.frame_id: kernel_cyclic_frames(spec)["can0"][sync.frame_id]})
    return rng, clock, sim, sync, cyc, Codec(spec)


def _board_view(sim):
    from support_sets import BoardView

    view = BoardView()
    for _, fid, data in sim.sent:
        view.feed(fid, data)
    return view


def _outcome(sim, clock, cyc, sync, head: str):
    """The run let finish, then what the board saw: ``(task, view, summary)``, the summary printed."""
    sim.run_until(clock.t + 0.1)
    task = cyc._tasks[sync.frame_id]
    view = _board_view(sim)
    summary = (f"{head}, {task.restarts} restarts ({cyc.stalls} on the stall rule, {cyc.false_stalls} not stalled), "
               f"{len(view.sync_ids)} syncs, {len(view.applied)} applied, {view.rejected} rejected, "
               f"spoiled {task.spoiled}")
    print(summary)
    return task, view, summary


def _scenario(seed: int):
    rng = random.Random(seed)
    slow = rng.choice([0.0, 0.01, 0.05])        # how often a system call is descheduled for ms
    def syscall_s(r: random.Random) -> float:
        return r.uniform(0.005e-3, 0.06e-3) + (r.uniform(0.2e-3, 4e-3) if r.random() < slow else 0.0)
    def copy_s(r: random.Random) -> float:
        return r.uniform(0.1e-6, 1e-6) + (r.uniform(0.1e-3, 2e-3) if r.random() < slow / 20 else 0.0)
    late = rng.choice([0.0, 0.2e-3, 1e-3])
    def timer_late_s(r: random.Random) -> float:
        return r.expovariate(1 / late) if late else 0.0
    loop_late = rng.choice([0.0, 1e-3, 5e-3])
    return rng, syscall_s, copy_s, timer_late_s, loop_late


@pytest.mark.parametrize("procfs", [False, True], ids=["clock", "procfs"])
@pytest.mark.parametrize("seed", range(12))
def test_no_set_is_ever_applied_torn_whatever_the_kernel_and_loop_timing(seed, procfs, spec, monkeypatch):
    """``procfs``: the kernel counts the frames it sent (/proc/net/can-bcm, Linux): the task places
    and checks each update from that count; else from the clock and the loopback alone."""
    import ammr.runtime.bcm as bcm
    from ammr.bridge.runtime import kernel_cyclic_frames

    from support_sets import BoardView, torn as torn_sets   # the board's rules for sets, on the frames seen

    rng, syscall_s, copy_s, timer_late_s, loop_late = _scenario(seed)
    clock = Clock()
    monkeypatch.setattr(bcm.time, "monotonic", clock)
    sim = SimBcm(clock, rng, syscall_s, copy_s, timer_late_s)
    if procfs:
        monkeypatch.setattr(bcm, "_frames_sent", lambda sock, fid: sim.frames_abs if sock is sim else None)
    sync = spec.frame("ArmSync")
    cs0 = kernel_cyclic_frames(spec)["can0"][sync.frame_id]
    build_s = rng.choice([0.05e-3, 0.3e-3, 1.5e-3])     # building a ring takes this long

    def ring(*args):
        clock.t += build_s * rng.uniform(0.5, 2.0)
        sim.run_until(clock.t)
        return cs0.ring(*args)

    import dataclasses
    cs = dataclasses.replace(cs0, ring=ring)
    codec = Codec(spec)

    def core_set(i: int) -> list[bytes]:
        return _moving_set(codec, i)

    task = bcm.KernelCyclicSetTask(sim, cs, core_set(0), clock.t)
    n_seen = 0
    due = clock.t
    i = 0
    while i < 300:
        # the loop wakes (late), sees what the kernel sent (stamped; 50-300 us loopback)
        wake = due + (rng.expovariate(1 / loop_late) if loop_late else 0.0)
        sim.run_until(wake)
        clock.t = max(clock.t, wake)
        for t, fid, data in sim.sent[n_seen:]:
            if t + 0.3e-3 <= clock.t:
                task.seen(fid, data, t + rng.uniform(0.05e-3, 0.3e-3))
                n_seen += 1
            else:
                break
        if clock.t >= due:
            i += 1
            if i % 50 < 40:
                task.command_changed(core_set(i), clock.t)     # moving: a new command every period
            elif clock.t - task.renewed_at >= task.span_s / 3:
                task.renew(clock.t)                           # holding: renewals only
            due += sync.period_s
            if due <= clock.t:
                due += sync.period_s * (int((clock.t - due) / sync.period_s) + 1)
    sim.run_until(clock.t + 0.1)

    view = BoardView()
    for _, fid, data in sim.sent:
        view.feed(fid, data)
    torn = torn_sets(view.applied)
    assert len(torn) <= task.late_spoils, (torn[:3], task.late_spoils)
    assert view.rejected <= task.spoiled + task.restarts, (view.rejected, task.spoiled, task.restarts)
    assert view.order_errors <= task.restarts
    steps = [(b - a) % 16 for a, b in zip(view.sync_ids, view.sync_ids[1:])]
    assert sum(s != 1 for s in steps) <= 2 * (task.spoiled + task.restarts)
    for fid, ctrs in view.counters.items():
        assert {(b - a) % 15 for a, b in zip(ctrs, ctrs[1:])} <= set(range(1, 7)), hex(fid)
    # The sets do get through: most of what the kernel sent is applied (the kernel's own lateness
    # slows it, so it sends fewer than the loop's 400 periods when its timer is late).
    syncs = len(view.sync_ids)
    print(f"seed {seed}: {syncs} syncs, {len(view.applied)} applied, {view.rejected} rejected, spoiled "
          f"{task.spoiled} (late {task.late_spoils}), restarts {task.restarts}, kept {task.kept}")
    assert syncs >= 80 and len(view.applied) >= 0.9 * syncs


class _Bus:
    channel = "vcan0"


@pytest.mark.parametrize("order", ["reads-first", "tick-first"])
@pytest.mark.parametrize("seed", range(8))
def test_a_loop_back_from_a_stall_with_its_loopback_unread_keeps_the_sequence(seed, order, spec, monkeypatch):
    """The whole kernel side (runtime.bcm.KernelCyclicTx: offers, ticks, the stall rule) against
    the simulated manager, with a loop that now and then stalls past the dead man's count (the
    cycle ends) and comes back with the loopback of what the kernel sent not all read: the newest
    frames it has read are up to a few ms old (a reader thread behind, a burst longer than one
    read). ``reads-first`` is the runner's order (the sockets read, then the core polled, then
    the tick); ``tick-first`` decides before reading anything of the stall, so the stall rule
    also fires on a cycle that was running. What must hold: no set applied torn, no alive
    counter ever repeated or stepping back (the board rejects those as sequence errors); in the
    runner's order every step within the profile's max delta; deciding blind, at most one
    sequence error per restart on the stall rule (the board loses that set and resynchronises)."""
    from support_sets import torn as torn_sets

    rng, clock, sim, sync, cyc, codec = _arm_set_on_sim(spec, monkeypatch, 1000 + seed)
    stall_p = rng.choice([1 / 40, 1 / 15])
    lag_max_s = rng.choice([0.3e-3, 2e-3, 6e-3])   # how old the newest loopback the loop has read may be

    due, i = clock.t, 0
    stalls = 0
    returns: list[float] = []
    read = _Loopback(sim, cyc, rng).read   # the loopback of what the kernel sent until a horizon
    while i < 400:
        wake = due + (rng.uniform(0.045, 0.15) if rng.random() < stall_p else rng.expovariate(1 / 0.5e-3))
        stalls += wake - due > 0.04
        if wake - due > 0.06:
            returns.append(wake)     # away longer than the count (and any lateness of the kernel's)
        sim.run_until(wake)
        clock.t = max(clock.t, wake)
        if order == "reads-first":
            read(clock.t - rng.uniform(0.3e-3, lag_max_s))
        due, i = _offer_when_due(cyc, codec, clock.t, due, i, sync.period_s)
        cyc.tick(clock.t)
        if order == "tick-first":
            read(clock.t - rng.uniform(0.3e-3, lag_max_s))
    task, view, summary = _outcome(sim, clock, cyc, sync, f"seed {seed}: {stalls} loop stalls")
    assert stalls >= 3 and task.restarts >= 1, summary          # the case under test happened
    for fid, errors in _sequence_errors(view, spec).items():
        assert len(errors) <= (0 if order == "reads-first" else cyc.stalls), (hex(fid), errors, summary)
    assert len(torn_sets(view.applied)) <= task.late_spoils, summary
    assert view.order_errors <= task.restarts, summary
    assert view.rejected <= task.spoiled + task.restarts, summary
    # Back from a stall, the first offer restarts the ended cycle at once (within its own system
    # calls), not after the stall rule's 2.5 periods of silence on the bus.
    stamps = [t for t, _, _ in sim.sent]
    gaps = [stamps[bisect.bisect_left(stamps, r)] - r for r in returns]
    assert returns and max(gaps) <= sync.period_s, (sorted(gaps)[-3:], summary)


@pytest.mark.parametrize("seed", range(10))
def test_a_loopback_read_late_while_the_kernel_sends_is_no_stall_and_restarts_keep_the_window(seed, spec,
                                                                                           monkeypatch):
    """The stall rule (nothing of ours seen for 2.5 periods while renewed) against what fooled it
    in the user-mode kernel (2026-12-17): (a) the kernel sending on while the loop reads its
    loopback a burst at a time, the newest frames read up to tens of ms old -- a restart then cut
    the set in flight and continued the sequence from the furthest the cycle could reach, up to
    ``count`` frames ahead of what was sent; (b) a renewal landing just after the cycle's last
    frame, which Linux's TX_READ reports as a full count (the timer stopped) -- the restart then
    continued from the renewals' reach, which a stopped cycle never got to. Either way the
    counters jumped past the board's forward window (6): every set rejected as a stale copy until
    its watchdog tripped, and a sync reject after it that the task had not spoiled. What must hold
    for every seed: no counter of any ID steps outside 1..max delta (no sequence error at all),
    no set applied torn, every rejected set one the task spoiled."""
    import ammr.runtime.bcm as bcm

    from support_sets import torn as torn_sets

    rng, clock, sim, sync, cyc, codec = _arm_set_on_sim(spec, monkeypatch, 3000 + seed)
    monkeypatch.setattr(bcm, "_frames_sent", lambda sock, fid: sim.frames_abs if sock is sim else None, raising=False)
    T = sync.period_s
    stall_p = rng.choice([1 / 60, 1 / 25])        # the loop away past the dead man's count
    behind_p = rng.choice([1 / 30, 1 / 12])       # the reader falls behind by a burst
    due, i = clock.t, 0
    lag_until, lag_s = -math.inf, 0.0
    blind = 0      # ticks with the kernel sending and nothing of the last 2.5 periods read: the case under test
    loopback = _Loopback(sim, cyc, rng)
    while i < 500:
        stall = rng.random() < stall_p
        wake = due + (rng.uniform(0.036, 0.06) if stall else rng.expovariate(1 / 0.5e-3))
        if stall and rng.random() < 0.6:
            # back just before the cycle's last frame: the renewal may land just after it (b)
            while sim.count > 1 and sim.next_t < math.inf:
                sim._fire(sim.next_t)
            if sim.next_t < math.inf:
                clock.t = max(clock.t, sim.next_t - 0.3e-3)
                wake = max(clock.t, sim.next_t - rng.uniform(0.0, 0.25e-3))
        sim.run_until(wake)
        clock.t = max(clock.t, wake)
        if clock.t >= lag_until and rng.random() < behind_p:
            lag_until, lag_s = clock.t + rng.uniform(0.03, 0.08), rng.uniform(0.025, 0.06)
        horizon = clock.t - (lag_s if clock.t < lag_until else rng.uniform(0.3e-3, 2e-3))
        loopback.read(horizon)
        n_seen = loopback.n_seen
        if sim.sent and sim.sent[-1][0] > horizon and sim.sent[-1][0] > clock.t - T and \
                (n_seen == 0 or sim.sent[n_seen - 1][0] < clock.t - 2.5 * T):
            blind += 1
        due, i = _offer_when_due(cyc, codec, clock.t, due, i, T)
        cyc.tick(clock.t)
    task, view, summary = _outcome(sim, clock, cyc, sync, f"seed {seed}: {blind} blind ticks")
    assert blind >= 3 and task.restarts >= 1, summary          # the cases under test happened
    for fid, errors in _sequence_errors(view, spec).items():
        assert not errors, (hex(fid), errors, summary)
    assert len(torn_sets(view.applied)) <= task.late_spoils, summary
    assert view.rejected <= task.spoiled, summary
    assert len(view.applied) >= 0.8 * len(view.sync_ids), summary


class _FakeArmCore:
    """The core's arm stream alone: a limiter toward a moving target, one step per period (as
    BridgeCore._arm_commands), with the two calls a planned ring makes (arm_step_from, arm_resync)."""

    def __init__(self, spec, codec) -> None:
        from ammr.bridge.core import _limited_step

        self.spec, self.codec, self._step = spec, codec, _limited_step
        self.period = spec.frame("ArmSync").period_s
        self.q = [0.1 * j for j in range(1, 7)]
        self.v = [0.0] * 6
        self.target = list(self.q)
        self.i = 0

    def arm_step_from(self, q, v):
        jl = self.spec.joint_limits
        out = [self._step(q[j], v[j], self.target[j], jl.velocity_max_rad_s[j], jl.acceleration_max_rad_s2[j],
                          self.period) for j in range(6)]
        return [o[0] for o in out], [o[1] for o in out]

    def arm_resync(self, q, v) -> None:
        self.q, self.v = list(q), list(v)

    def poll(self, t: float) -> list[bytes]:
        from ammr.protocol.messages import ArmSync, JointCommand

        # a target that swings the joints near their speed limits
        self.target = [0.1 * j + 0.6 * math.sin(2 * math.pi * t / 1.5 + j) for j in range(1, 7)]
        self.q, self.v = self.arm_step_from(self.q, self.v)
        self.i += 1
        sid, ctr = self.i % 16, self.i % 15
        ff = self.spec.frame("JointCommand_1").signal("velocity_ff_rad_s")
        return [self.codec.encode(JointCommand(j + 1, sid, self.q[j], max(ff.minimum, min(ff.maximum, self.v[j]))),
                                  counter=ctr)[1] for j in range(6)] + [self.codec.encode(ArmSync(sid, 63), counter=ctr)[1]]


@pytest.mark.parametrize("seed", range(6))
def test_a_planned_ring_keeps_every_applied_step_within_the_joint_limits(seed, spec, monkeypatch):
    """The kernel set with the core's stepper (kernel_cyclic_frames(core=...)): whatever the two
    clocks do -- a kernel timer late by random amounts (it sends fewer sets than the loop makes),
    a loop late or stalled past the dead man's count -- the sets the board applies step within
    the joints' velocity limit (first difference) and acceleration limit (second difference),
    what the arm board's own checks read. Restarts (the cycle ended) are gaps, not steps.
    (The ring without the stepper -- the core's set, then held sets -- fails every seed here,
    2026-12-17: steps of 2-3x the velocity limit, changes of 47-113x the acceleration limit.)"""
    import can.interfaces.socketcan.socketcan as sc

    import ammr.runtime.bcm as bcm
    from ammr.bridge.runtime import kernel_cyclic_frames

    from support_sets import IDS

    rng, syscall_s, copy_s, timer_late_s, loop_late = _scenario(2000 + seed)
    clock = Clock()
    monkeypatch.setattr(bcm.time, "monotonic", clock)
    sim = SimBcm(clock, rng, syscall_s, copy_s, lambda r: r.expovariate(1 / 60e-6))   # late timers: a slow kernel
    monkeypatch.setattr(sc, "create_bcm_socket", lambda channel: sim)
    codec = Codec(spec)
    core = _FakeArmCore(spec, codec)
    sync = spec.frame("ArmSync")
    cyc = bcm.KernelCyclicTx(_Bus(), {sync.frame_id: kernel_cyclic_frames(spec, core=core)["can0"][sync.frame_id]})
    n_seen, due, i = 0, clock.t, 0
    while i < 400:
        stall = rng.random() < 1 / 50
        wake = due + (rng.uniform(0.045, 0.12) if stall else rng.expovariate(1 / max(loop_late, 0.3e-3)))
        sim.run_until(wake)
        clock.t = max(clock.t, wake)
        while n_seen < len(sim.sent) and sim.sent[n_seen][0] + 0.3e-3 <= clock.t:
            t, fid, data = sim.sent[n_seen]
            cyc.seen(fid, t + rng.uniform(0.05e-3, 0.3e-3), data)
            n_seen += 1
        if clock.t >= due:
            i += 1
            for fid, data in zip(IDS, core.poll(clock.t)):
                cyc.offer(fid, data, clock.t)
            due += sync.period_s
            if due <= clock.t:
                due += sync.period_s * (int((clock.t - due) / sync.period_s) + 1)
        cyc.tick(clock.t)
    sim.run_until(clock.t + 0.1)
    task = cyc._tasks[sync.frame_id]

    # The sets the board applies, in order, with when: a sync applies the members before it with its set id.
    pending: dict[int, tuple[int, float]] = {}
    applied: list[tuple[float, list[float]]] = []
    for t, fid, data in sim.sent:
        codec.reset_e2e(None)
        msg = codec.decode(fid, data)
        if fid == sync.frame_id:
            if len(pending) == 6 and all(p[0] == msg.set_id for p in pending.values()):
                applied.append((t, [pending[j][1] for j in range(1, 7)]))
            pending.clear()
        else:
            pending[msg.joint] = (msg.set_id, msg.position_rad)
    jl = spec.joint_limits
    T = sync.period_s
    worst_v = worst_a = 0.0
    for (ta, a), (tb, b), (tc, c) in zip(applied, applied[1:], applied[2:]):
        if tc - ta > 3.5 * T:          # a gap (the cycle ended, a restart): not a step
            continue
        for j in range(6):
            worst_v = max(worst_v, abs(c[j] - b[j]) / (jl.velocity_max_rad_s[j] * T))
            worst_a = max(worst_a, abs((c[j] - b[j]) - (b[j] - a[j])) / (jl.acceleration_max_rad_s2[j] * T * T))
    summary = (f"seed {seed}: {len(applied)} applied, restarts {task.restarts}, spoiled {task.spoiled}, "
               f"worst step {worst_v:.3f} of the velocity limit, worst change {worst_a:.3f} of the acceleration limit")
    print(summary)
    assert len(applied) >= 250, summary
    assert worst_v <= 1.0 + 1e-3 and worst_a <= 1.0 + 0.05, summary
    # what the runner's bus statistics report of the set (RealtimeBusStats.kernel_*)
    assert cyc.set_counts() == (task.updates, task.bumps, task.spoiled) and task.updates >= 300


@pytest.mark.parametrize("seed", range(3))
def test_the_phase_lock_keeps_the_kernel_sets_at_the_loops_rate_and_lead(seed, spec, monkeypatch):
    """The kernel's timer re-arms from when it fired, so it is only ever late (here ~25 us a
    frame, as measured in the user-mode kernel: its sets come every ~8.18 ms, 3 % fewer than the
    loop's). Locked (the default), the task trims the interval so that the kernel sends one set
    per loop update, each starting ~lead_s after it; unlocked (the baseline, the same seed) it
    falls behind and a core set is replaced unsent every ~40. What must hold: locked, the board
    applies at least 99.5 % as many sets as the loop made, and the sets start within a frame
    interval of lead_s after their update, once locked; every applied step within the limits."""
    import functools

    import can.interfaces.socketcan.socketcan as sc

    import ammr.runtime.bcm as bcm
    from ammr.bridge.runtime import kernel_cyclic_frames

    from support_sets import IDS

    def run(lock: bool):
        rng = random.Random(4000 + seed)
        clock = Clock()
        monkeypatch.setattr(bcm.time, "monotonic", clock)
        sim = SimBcm(clock, rng, lambda r: r.uniform(5e-6, 60e-6), lambda r: r.uniform(0.1e-6, 1e-6),
                     lambda r: r.expovariate(1 / 25e-6))
        monkeypatch.setattr(sc, "create_bcm_socket", lambda channel: sim)
        monkeypatch.setattr(bcm, "_frames_sent", lambda sock, fid: sim.frames_abs if sock is sim else None)
        orig = bcm.KernelCyclicSetTask.__init__
        monkeypatch.setattr(bcm.KernelCyclicSetTask, "__init__", functools.partialmethod(orig, phase_lock=lock))
        codec = Codec(spec)
        core = _FakeArmCore(spec, codec)
        sync = spec.frame("ArmSync")
        cyc = bcm.KernelCyclicTx(_Bus(), {sync.frame_id: kernel_cyclic_frames(spec, core=core)["can0"][sync.frame_id]})
        loopback = _Loopback(sim, cyc, rng)
        due, updates, t_start = clock.t, [], clock.t
        while len(updates) < 750:          # 6 s of a moving arm
            wake = due + rng.expovariate(1 / 0.4e-3)
            sim.run_until(wake)
            clock.t = max(clock.t, wake)
            loopback.read(clock.t - rng.uniform(0.05e-3, 0.3e-3))
            if clock.t >= due:
                updates.append(clock.t)
                for fid, data in zip(IDS, core.poll(clock.t)):
                    cyc.offer(fid, data, clock.t)
                due += sync.period_s
            cyc.tick(clock.t)
        monkeypatch.setattr(bcm.KernelCyclicSetTask, "__init__", orig)
        task = cyc._tasks[sync.frame_id]
        view = _board_view(sim)
        # when each set's first frame went out, after the first second (the lock settled)
        firsts = [t for t, fid, _ in sim.sent if fid == IDS[0] and t > t_start + 1.0]
        leads = []
        for t in firsts:
            i = bisect.bisect_right(updates, t) - 1
            if i >= 0:
                leads.append(t - updates[i])
        t_end = clock.t
        applied_rate = sum(1 for t, fid, _ in sim.sent if fid == sync.frame_id and t > t_start + 1.0) / (t_end - t_start - 1.0)
        return task, view, applied_rate, leads

    locked, view, rate_locked, leads = run(True)
    unlocked, _, rate_unlocked, _ = run(False)
    loop_rate = 1 / spec.frame("ArmSync").period_s
    leads.sort()
    summary = (f"seed {seed}: syncs/s locked {rate_locked:.2f}, unlocked {rate_unlocked:.2f} (loop {loop_rate:.0f}); "
               f"lead p5 {leads[len(leads) // 20] * 1e3:.2f} ms, p95 {leads[-len(leads) // 20] * 1e3:.2f} ms "
               f"(target {locked.lead_s * 1e3:.2f}); interval {locked._ival_us} us (nominal {locked.nominal_ival_us}); "
               f"spoiled {locked.spoiled}, rejected {view.rejected}")
    print(summary)
    assert rate_locked >= 0.995 * loop_rate, summary
    assert rate_unlocked < 0.985 * loop_rate, summary          # the case under test happened
    assert locked.lead_s - locked.ival_s <= leads[len(leads) // 20] and leads[-len(leads) // 20] <= locked.lead_s + locked.ival_s, summary
    assert view.rejected <= locked.spoiled, summary
