"""The arm board: latched joint targets applied together on ArmSync, the per-joint trajectory
interpolator, the command watchdog, joint limits, following-error supervision and feedback.

Behaviour, each from the spec (``B`` = behaviour.toml, ``R`` = robot.toml, ``D`` = ammr.dbc):

- **Latch and sync** (D JointCommand_1..6, ArmSync). ``JointCommand_j`` (E2E checked by the base
  class) latches a pending target ``(position, velocity_ff, set_id)`` for joint ``j``.
  ``ArmSync(set_id, joint_mask)`` applies the pending targets of every joint in the mask together
  iff each of them has a pending target with that ``set_id`` that came with the sync's E2E
  alive counter (the host writes one counter into the seven frames of a set, so a target sent
  for an earlier set with a recycled ``set_id`` does not match); otherwise the whole sync is
  rejected: ``ArmStatus.sync_rejects`` +1, fault ``sync_torn`` (B [faults.arm]), and the targets
  in effect stay as they were -- never a torn mix. An empty mask is rejected too (an empty set is
  an incomplete one, and it must not feed the watchdog). A sync, applied or rejected, consumes
  the pending targets of its ``set_id``; pending targets of other sets stay (CAN arbitration
  delivers two queued sets as all their JointCommands, then both syncs). A pending target
  expires after B [frames.JointCommand] ``timeout_s``, so a stale one can never complete a later
  set with a recycled ``set_id``; a hold discards them all. ``sync_torn`` clears with the next
  applied sync; ``applied_set_id`` is the set in effect (255 until the first). Joints outside
  the mask keep their targets.
- **Only while OPERATIONAL** and no e-stop latched (B [estop]); otherwise JointCommand/ArmSync are
  refused (``refuse``: counted in ``rx.ignored_requests``).
- **Limits, clamped and flagged** (R [arm] position_min/max_rad, B [limits.joints]). The rule for
  the status bits (evaluated per joint at every applied sync, for the joints in the set):

  * ``position_clamped``: a target outside the position limits is clamped to them. The bit (and
    the joint's JointState ``clamped`` bit) is set by a sync that clamped a position and cleared
    by the next sync that did not.
  * ``velocity_clamped``: the velocity feed-forward beyond ``velocity_max_rad_s`` is clamped, or
    the new target needs more than that velocity to be reached within one command period:
    ``|s_k| > v_max`` with ``s_k = (p_k - p_k-1) / T``, ``T`` = B [frames.ArmSync] period_s (the
    targets are samples of the host's trajectory on the nominal command period; the arrival
    jitter of the syncs is the bus's, not the trajectory's).
  * ``acceleration_clamped``: the target sequence needs more than ``acceleration_max_rad_s2``:
    ``|s_k - s_k-1| > a_max T`` (the second difference; every trajectory within the limits,
    sampled every ``T``, passes it exactly, so a host streaming a feasible trajectory never sees
    the bit). Both tests allow the position resolution of the JointCommand signal. After a hold
    the history restarts from the reference (``p_k-1 = r``, ``s_k-1 = v_r``).
  * ``velocity_clamped`` / ``acceleration_clamped`` are statuses: once a sync hits a limit the
    bit stays while the interpolator is still absorbing that command (its reference has not
    caught up with the goal: ``|g - r| <= a_max T^2`` and ``|g' - v_r| <= a_max T``), and clears
    at the first check (JointState rate) where it has caught up and the latest sync hit nothing.
    The joint's ``clamped`` bit is the OR of its three conditions. A hold (watchdog, e-stop,
    disable, fault) clears all three: no target is in effect any more. (A host that streams
    positions without feed-forward asks for a stop at every target, so its reference trails the
    stream and a latched status clears only when the stream comes to rest.)
- **Interpolator** (:class:`JointInterpolator`, stepped with the physics): moves each joint's
  reference ``r`` toward its goal ``g(t) = p + v_ff (t - t_sync)`` (extrapolated with the
  feed-forward for at most one sync period plus its jitter, B [frames.ArmSync], then still;
  clamped to the position limits) as a time-optimal tracker: ``|v_r| <= v_max``,
  ``|a_r| <= a_max``, and it decelerates on the discrete stopping curve so that it lands
  exactly on a still goal without overshoot. While the goal moves it also keeps the stopping
  distance inside the position limits.
- **Watchdog** (B [frames.ArmSync] timeout_s, [reactions.arm_watchdog]): no applied sync for the
  timeout -> hold_position (each joint decelerates at its ``acceleration_max_rad_s2`` to a stop
  and holds there), fault ``command_timeout``, arm_mode HOLDING; the next applied sync clears the
  fault and resumes (resume = on_valid_command). A fresh enable starts the watchdog clock.
- **E-stop, host heartbeat loss, disable, FAULT** (B [estop], [reactions.heartbeat_lost]): hold
  the same way; arm_mode ESTOP (e-stop latched) or DISABLED (not OPERATIONAL). Until the first
  applied sync after an enable the arm holds (arm_mode HOLDING).
- **Following error** (R [arm.servo] following_error_max_rad), checked at the JointState rate:
  ``|r - q| > following_error_max_rad`` sets fault ``following_error`` (JointState bit
  ``following_error``); if the joint's measured speed is below the JointState velocity
  resolution at the same time (it does not move while its error grows) also ``joint_stalled``
  (bit ``stalled``). Both are fatal (:meth:`fatal_mask`): the node goes to FAULT, every joint
  holds, and the reference of a joint with a following error is set to its measured position
  (so it does not jump when the obstruction goes). FaultClear clears them once no joint's error
  is beyond the limit; then a new enable is needed.
- **Feedback** (B [frames.JointState], [frames.ArmStatus] period_s): JointState_1..6 (measured
  position = true angle, quantised to the signal's resolution by the codec; velocity; current;
  joint_status bits B [faults.joint]: clamped, following_error, stalled, in_motion = the
  reference moves or the measured speed is at least the velocity resolution), ArmStatus
  (counters wrap at 256, the 8-bit signals), heartbeat from the base class. The board's frames
  are staggered against the host's sync (as real timers are not aligned). Values are the last
  physics tick's (the board's control loop samples on the world's grid).
- **Events** (``events``): state changes and faults (base class), ``sync_rejected`` (the first
  of a run of rejected syncs, with the missing joints; all are counted), ``watchdog``,
  ``watchdog_resume``, ``following_error``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ammr.firmware_spec.spec import Spec
from ammr.plant_models.firmware.base import FirmwareNode, NodeState, signal_modulus
from ammr.plant_models.physics.joints import ArmJoints
from ammr.plant_models.physics.world import World
from ammr.protocol.messages import ArmMode, ArmStatus, ArmSync, JointCommand, JointState

__all__ = ["ArmBoard", "JointInterpolator"]

S = NodeState



def _sat(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class JointInterpolator:
    """The arm board's per-joint reference generator (firmware), a World component stepped just
    before :class:`~ammr.plant_models.physics.joints.ArmJoints`.

    It writes the reference into the joints' ``q_ref`` / ``v_ref`` lists: over each step the
    reference moves on a straight line with slope ``v_ref`` ending at ``q_ref`` (semi-implicit:
    the velocity is updated first, then the position with the new velocity), which is the
    contract the servo model integrates exactly.

    Tracking (per joint): goal ``g``, goal velocity ``vg`` (see :meth:`goal_at`); in the goal's
    frame the error is ``e = g - r`` and the relative speed wanted is the exact discrete stopping
    curve: braking from ``v1`` in steps of ``a dt`` covers ``dt ((n+1) v1 - a dt n (n+1) / 2)``
    (``n + 1`` steps, the last one <= ``a dt``), so the largest ``v1`` that stops exactly after
    distance ``d`` is ``u(d) = d / ((n+1) dt) + a dt n / 2`` with
    ``n = floor(sqrt(1/4 + 2 d / (a dt^2)) - 1/2)`` (piecewise linear between the braking grid
    points ``a dt^2 n (n+1) / 2``, below the continuous ``sqrt(2 a d)``; ``n = 0`` lands in one
    step). The reference velocity moves toward ``vg + sign(e) u`` by at most ``a dt`` and is
    limited to ``+-v_max``; a reference on the curve follows it down by exactly ``a dt`` per step
    and lands on a still goal exactly. Holding: the velocity goes to zero at ``a`` and the
    reference stays.
    """

    def __init__(self, spec: Spec, joints: ArmJoints) -> None:
        jl = spec.joint_limits
        n = joints.n
        self.n = n
        self.vmax = list(jl.velocity_max_rad_s)         # behaviour.toml [limits.joints]
        self.amax = list(jl.acceleration_max_rad_s2)    # behaviour.toml [limits.joints]
        self.lo = list(jl.position_min_rad)             # robot.toml [arm] position_min_rad
        self.hi = list(jl.position_max_rad)             # robot.toml [arm] position_max_rad
        sync = spec.frame("ArmSync")
        # The goal is extrapolated with the feed-forward until the next sync is due at the latest.
        self.horizon_s = sync.period_s + sync.jitter_s  # behaviour.toml [frames.ArmSync]
        self.r = joints.q_ref                           # shared with the servos (mutated in place)
        self.v = joints.v_ref
        self.goal_q = [0.0] * n
        self.goal_v = [0.0] * n
        self.goal_t = [0.0] * n
        self.tracking = [False] * n
        self.idle = [True] * n
        self.locked = [False] * n   # on a moving goal (fast path)
        self._dt = -1.0
        self._c: list[tuple[float, ...]] = []

    def reset(self, q: Sequence[float]) -> None:
        """Hold still at ``q`` (boot: the firmware starts from its encoders)."""
        for j in range(self.n):
            self.reset_joint(j, q[j])

    def reset_joint(self, j: int, q: float) -> None:
        self.r[j] = q
        self.v[j] = 0.0
        self.tracking[j] = False
        self.idle[j] = True
        self.locked[j] = False

    def hold(self) -> None:
        """Every joint decelerates at its acceleration limit and holds where it stops."""
        for j in range(self.n):
            self.tracking[j] = False
            self.locked[j] = False
            self.idle[j] = self.v[j] == 0.0

    def set_goal(self, j: int, q: float, v: float, t_s: float) -> None:
        self.goal_q[j], self.goal_v[j], self.goal_t[j] = q, v, t_s
        self.tracking[j] = True
        self.idle[j] = False
        self.locked[j] = False

    def goal_at(self, j: int, t_s: float) -> tuple[float, float]:
        """Goal position and velocity of joint ``j`` at ``t_s`` (tracking joints)."""
        tau = t_s - self.goal_t[j]
        vg = self.goal_v[j]
        if tau >= self.horizon_s:
            tau, vg = self.horizon_s, 0.0
        elif tau < 0.0:
            tau = 0.0
        g = self.goal_q[j] + self.goal_v[j] * tau
        if g > self.hi[j]:
            return self.hi[j], 0.0
        if g < self.lo[j]:
            return self.lo[j], 0.0
        return g, vg

    def caught_up(self, j: int, t_s: float, period_s: float) -> bool:
        """The reference is on the goal trajectory, within what one command period of sampling
        of a feasible trajectory leaves (``a_max T^2`` and ``a_max T``)."""
        if not self.tracking[j]:
            return True
        g, vg = self.goal_at(j, t_s)
        a = self.amax[j]
        return abs(g - self.r[j]) <= a * period_s * period_s and abs(vg - self.v[j]) <= a * period_s

    def _constants(self, dt_s: float) -> None:
        self._dt = dt_s
        self._c = [(a * dt_s, a * dt_s * dt_s, 2.0 / (a * dt_s * dt_s), vm, lo, hi)
                   for a, vm, lo, hi in zip(self.amax, self.vmax, self.lo, self.hi)]
        self._brake = [(0.5 / a, 0.5 * dt_s) for a in self.amax]

    def step(self, t_s: float, dt_s: float) -> None:
        if dt_s != self._dt:
            self._constants(dt_s)
        idle, r, v, tracking, locked = self.idle, self.r, self.v, self.tracking, self.locked
        gq, gv, gt, hz, consts = self.goal_q, self.goal_v, self.goal_t, self.horizon_s, self._c
        t0 = t_s - dt_s
        sqrt = math.sqrt
        for j in range(self.n):
            if idle[j]:
                continue
            if locked[j]:
                # On a goal moving at constant velocity: stay on it while the goal extrapolates
                # and the braking distance stays inside the position limits (else the full path).
                tau = t_s - gt[j]
                if tau < hz:
                    rj = gq[j] + gv[j] * tau
                    vj = v[j]
                    inv2a, half_dt = self._brake[j]
                    room = consts[j][5] - rj if vj > 0.0 else rj - consts[j][4]
                    if room > vj * vj * inv2a + (vj if vj > 0.0 else -vj) * half_dt:
                        r[j] = rj
                        continue
                locked[j] = False
            a_dt, a_dt2, k2, vm, lo, hi = consts[j]
            vj = v[j]
            if not tracking[j]:
                # hold_position: brake at the acceleration limit, then stay.
                if vj > a_dt:
                    vj -= a_dt
                elif vj < -a_dt:
                    vj += a_dt
                else:
                    vj = 0.0
                    idle[j] = True
                r[j] += vj * dt_s
                v[j] = vj
                continue
            rj = r[j]
            # The goal at the start of the step (as goal_at, inlined).
            tau = t0 - gt[j]
            vg = gv[j]
            if tau >= hz:
                g = gq[j] + vg * hz
                vg = 0.0
            elif tau > 0.0:
                g = gq[j] + vg * tau
            else:
                g = gq[j]
            if g > hi:
                g, vg = hi, 0.0
            elif g < lo:
                g, vg = lo, 0.0
            e = g - rj
            # Wanted velocity: on the goal in this step if the stopping curve allows it
            # (u(d) >= d/dt  <=>  d <= a dt^2), else the stopping curve.
            if -a_dt2 < e < a_dt2:
                vd = vg + e / dt_s
                land = True
            else:
                d = e if e > 0.0 else -e
                n = (sqrt(0.25 + d * k2) - 0.5) // 1.0
                u = d / ((n + 1.0) * dt_s) + a_dt * n * 0.5
                vd = vg + u if e > 0.0 else vg - u
                land = False
            if vd > vm:
                vd, land = vm, False
            elif vd < -vm:
                vd, land = -vm, False
            if vg != 0.0:
                # A moving goal stops dead at a position limit: keep the braking distance inside.
                if vd > 0.0:
                    d = hi - rj if hi > rj else 0.0
                    n = (sqrt(0.25 + d * k2) - 0.5) // 1.0
                    cap = d / ((n + 1.0) * dt_s) + a_dt * n * 0.5
                    if vd > cap:
                        vd, land = cap, False
                elif vd < 0.0:
                    d = rj - lo if rj > lo else 0.0
                    n = (sqrt(0.25 + d * k2) - 0.5) // 1.0
                    cap = d / ((n + 1.0) * dt_s) + a_dt * n * 0.5
                    if -vd > cap:
                        vd, land = -cap, False
            dv = vd - vj
            if dv > a_dt:
                vj += a_dt
                rj += vj * dt_s
            elif dv < -a_dt:
                vj -= a_dt
                rj += vj * dt_s
            elif land:
                vj = vd
                rj = g + vg * dt_s  # exactly on the goal (no rounding drift)
                if vg == 0.0:
                    if e == 0.0:
                        idle[j] = True
                elif vj == vg:
                    locked[j] = True
            else:
                vj = vd
                rj += vj * dt_s
            r[j] = rj
            v[j] = vj


class ArmBoard(FirmwareNode):
    """The emulated arm board. ``joints`` (the servo physics, with ``stalled`` for fault injection
    and the true angles ``q``) and ``interpolator`` are World components added here."""

    def __init__(self, spec: Spec, world: World, *, t0_s: float = 0.0, q0_rad: Sequence[float] | None = None) -> None:
        self.world = world
        arm = spec.robot.arm
        self.n = arm.n_joints
        js = spec.frame("JointState_1")
        self._sig_q = js.signal("position_rad")
        self._sig_v = js.signal("velocity_rad_s")
        self._sig_i = js.signal("current_a")
        self._v_res = self._sig_v.scale                              # D JointState velocity resolution
        self._q_res = spec.frame("JointCommand_1").signal("position_rad").scale  # D JointCommand resolution
        self.joints = ArmJoints(arm, q0_rad=q0_rad, velocity_resolution_rad_s=self._v_res)
        self.interpolator = JointInterpolator(spec, self.joints)
        # The board's control loop runs on the world's fixed physics grid (the spec has no control
        # rate): the reference first, then the servos follow it.
        world.add(self.interpolator)
        world.add(self.joints)
        self.limits = spec.joint_limits
        sync = spec.frame("ArmSync")
        self.period_s = sync.period_s                                # B [frames.ArmSync] period_s
        self.watchdog_s = sync.timeout_s                             # B [frames.ArmSync] timeout_s
        self.pending_life_s = spec.frame("JointCommand_1").timeout_s  # B [frames.JointCommand] timeout_s
        self.following_error_max_rad = arm.servo.following_error_max_rad  # R [arm.servo]
        self._full_mask = (1 << self.n) - 1
        T, qres = self.period_s, self._q_res
        lim = spec.joint_limits
        # Per joint: position limits (R [arm]), velocity/acceleration limits (B [limits.joints])
        # and the tolerances of the sequence tests (module docstring).
        self._jlim = [(lim.position_min_rad[j], lim.position_max_rad[j], lim.velocity_max_rad_s[j],
                       lim.velocity_max_rad_s[j] + qres / T, lim.acceleration_max_rad_s2[j] * T + 2.0 * qres / T)
                      for j in range(self.n)]
        fa = lambda name: spec.fault_bit("arm", name)  # noqa: E731  B [faults.arm]
        self._m_pos, self._m_vel, self._m_acc = fa("position_clamped"), fa("velocity_clamped"), fa("acceleration_clamped")
        self._m_torn, self._m_timeout = fa("sync_torn"), fa("command_timeout")
        self._m_ferr, self._m_stall = fa("following_error"), fa("joint_stalled")
        fb = spec.faults["joint"]                                    # B [faults.joint]
        self._jb_clamped = 1 << fb["clamped"]
        self._jb_ferr = 1 << fb["following_error"]
        self._jb_stalled = 1 << fb["stalled"]
        self._jb_motion = 1 << fb["in_motion"]
        st = spec.frame("ArmStatus")  # D ArmStatus: counts wrap at their signals' width
        self._no_set_id = st.signal("applied_set_id").raw_max
        self._wraps = tuple(signal_modulus(st.signal(n)) for n in ("sync_rejects", "e2e_crc_errors", "e2e_seq_errors"))
        self._temp_sig = st.signal("temperature_c")
        super().__init__(spec, "arm", t0_s=t0_s)

    # -- lifecycle ------------------------------------------------------------------------------
    def on_boot(self, t_s: float) -> None:
        n = self.n
        self.last_sync_s = t_s
        self.watchdog_tripped = False
        self.holding = True            # no target in effect (until the first applied sync)
        self.applied_set_id = self._no_set_id  # D ArmStatus applied_set_id: its maximum (255) before the first
        self.sync_rejects = 0
        self._rejecting = False
        self._pend_set = [-1] * n
        self._pend_t = [0.0] * n
        self._pend_q = [0.0] * n
        self._pend_v = [0.0] * n
        self._pend_ctr = [-1] * n      # the E2E alive counter each pending target came with
        self._jc_checkers = [self.codec.checkers[f"JointCommand_{j + 1}"] for j in range(n)]  # this boot's codec
        self._pos_clamped = [False] * n
        self._vel_flag = [False] * n   # velocity_clamped status per joint (see the module docstring)
        self._acc_flag = [False] * n
        self._vel_hit = [False] * n    # the latest sync of the joint hit the limit
        self._acc_hit = [False] * n
        self._ferr = [False] * n       # latched until the fault is cleared
        self._stall = [False] * n
        self._hist_ok = [False] * n    # target history valid (else restart from the reference)
        self._hist_p = [0.0] * n
        self._hist_s = [0.0] * n
        self.interpolator.reset(self.joints.q)   # the firmware starts from its encoders, holding
        # Stagger the board's frames after the host's sync (JointState) and apart from each other.
        self.add_periodic_frame(self.spec.frame("JointState_1"), self._joint_states, t_s, 0.0015)
        self.add_periodic_frame("ArmStatus", self._status_msg, t_s, 0.0041)

    # -- commands -------------------------------------------------------------------------------
    def handle(self, msg, t_s: float) -> None:
        cls = msg.__class__
        if cls is JointCommand:
            self._latch(msg, t_s)
        elif cls is ArmSync:
            self._sync(msg, t_s)
        else:
            super().handle(msg, t_s)

    def _accepting(self, what: str, t_s: float) -> bool:
        if self.state is not S.OPERATIONAL or self.estop_latched:
            self.refuse(t_s, f"{what} ignored in state {self.state.name.lower()}"
                        + (" (e-stop latched)" if self.estop_latched else ""))
            return False
        return True

    def _latch(self, msg: JointCommand, t_s: float) -> None:
        if not self._accepting("JointCommand", t_s):
            return
        j = msg.joint - 1
        if 0 <= j < self.n:
            self._pend_set[j] = msg.set_id
            self._pend_t[j] = t_s
            self._pend_q[j] = msg.position_rad
            self._pend_v[j] = msg.velocity_ff_rad_s
            ctr = self._jc_checkers[j].last_counter   # the counter of the frame just accepted
            self._pend_ctr[j] = -1 if ctr is None else ctr

    def _sync(self, msg: ArmSync, t_s: float) -> None:
        if not self._accepting("ArmSync", t_s):
            return
        mask = msg.joint_mask & self._full_mask
        sid = msg.set_id
        pend, t_old = self._pend_set, t_s - self.pending_life_s
        ctr, pctr = self.codec.checkers["ArmSync"].last_counter, self._pend_ctr
        members = [j for j in range(self.n) if mask >> j & 1]
        # A member is a target sent *for this set*: its set_id and the alive counter of its
        # JointCommand equal the sync's (the host writes the set's counter into all seven
        # frames). set_id wraps every 16 sets and the counter every 15, so a target delayed or
        # duplicated by a whole number of set_id wraps no longer matches. The pair repeats every
        # 240 sets (1.92 s): a target delayed by a multiple of that (within a period) is the
        # residual (behaviour.toml [frames.ArmSync]).
        missing = [j + 1 for j in members if pend[j] != sid or pctr[j] != ctr or self._pend_t[j] < t_old]
        if not members or missing:
            self._consume(sid)
            self.sync_rejects += 1
            if not self._rejecting:  # a run of rejected syncs is logged once, counted always
                self._rejecting = True
                self.log(t_s, "sync_rejected", f"set {sid}: " + (f"joints {missing} have no target of this set"
                                                                  if members else "empty joint mask"))
            self.set_fault("sync_torn", t_s)
            return
        self._apply(members, t_s)
        self._consume(sid)
        self.applied_set_id = sid
        self._rejecting = False
        if self.faults & self._m_torn:
            self.clear_fault_bits(self._m_torn, t_s)
        self.last_sync_s = t_s
        self.holding = False
        if self.watchdog_tripped:
            # B [reactions.arm_watchdog] resume = on_valid_command
            self.watchdog_tripped = False
            self.clear_fault("command_timeout", t_s)
            self.log(t_s, "watchdog_resume")

    def _consume(self, set_id: int | None = None) -> None:
        """Forget the pending targets of ``set_id`` (all of them if None)."""
        pend = self._pend_set
        for j in range(self.n):
            if set_id is None or pend[j] == set_id:
                pend[j] = -1

    def _apply(self, members: list[int], t_s: float) -> None:
        ip = self.interpolator
        T = self.period_s
        hist_ok, hist_p, hist_s = self._hist_ok, self._hist_p, self._hist_s
        vel_flag, acc_flag = self._vel_flag, self._acc_flag
        for j in members:
            p, vff = self._pend_q[j], self._pend_v[j]
            lo, hi, vmax, v_tol, a_tol = self._jlim[j]
            pc = lo if p < lo else hi if p > hi else p          # R [arm] position limits
            vc = -vmax if vff < -vmax else vmax if vff > vmax else vff  # B [limits.joints]
            self._pos_clamped[j] = pc != p
            # Feasibility of the target sequence within one command period (module docstring).
            if not hist_ok[j]:
                hist_p[j], hist_s[j] = ip.r[j], ip.v[j]
                hist_ok[j] = True
            s = (pc - hist_p[j]) / T
            ds = s - hist_s[j]
            v_hit = vc != vff or s > v_tol or s < -v_tol
            a_hit = ds > a_tol or ds < -a_tol
            hist_p[j], hist_s[j] = pc, s
            self._vel_hit[j], self._acc_hit[j] = v_hit, a_hit
            vel_flag[j] = v_hit or (vel_flag[j] and not ip.caught_up(j, t_s, T))
            acc_flag[j] = a_hit or (acc_flag[j] and not ip.caught_up(j, t_s, T))
            ip.set_goal(j, pc, vc, t_s)
        self._update_limit_faults(t_s)

    def _update_limit_faults(self, t_s: float) -> None:
        for mask, flags in ((self._m_pos, self._pos_clamped), (self._m_vel, self._vel_flag),
                            (self._m_acc, self._acc_flag)):
            on = True in flags
            if on != bool(self.faults & mask):
                if on:
                    self.set_fault_bits(mask, t_s)
                else:
                    self.clear_fault_bits(mask, t_s)

    def set_fault_bits(self, mask: int, t_s: float) -> None:
        """``set_fault`` by mask (one bit of [faults.arm])."""
        for name, bit in self.spec.faults["arm"].items():
            if mask == 1 << bit:
                self.set_fault(name, t_s)

    def _hold(self, t_s: float) -> None:
        self.interpolator.hold()
        self.holding = True
        self._consume()
        for j in range(self.n):
            self._hist_ok[j] = False
            self._pos_clamped[j] = self._vel_flag[j] = self._acc_flag[j] = False
        self._update_limit_faults(t_s)

    def on_state_change(self, old, new, t_s: float) -> None:
        if new is not S.OPERATIONAL:
            self._hold(t_s)
        if new is S.FAULT:
            # A joint that cannot follow is held where it is, so it does not jump when freed.
            for j in range(self.n):
                if self._ferr[j]:
                    self.interpolator.reset_joint(j, self.joints.q[j])
        if new is S.OPERATIONAL and old is not S.OPERATIONAL:
            # A fresh enable starts the watchdog clock: the host has one timeout to send a set.
            self._hold(t_s)
            self.last_sync_s = t_s
            self.watchdog_tripped = False
            self.clear_fault("command_timeout", t_s)
            self.clear_fault("host_lost", t_s)

    def on_estop(self, t_s: float) -> None:
        self._hold(t_s)

    def on_host_lost(self, t_s: float) -> None:
        self._hold(t_s)

    # -- time -----------------------------------------------------------------------------------
    def on_time(self, t_s: float) -> None:
        super().on_time(t_s)
        if self._watchdog_armed() and t_s - self.last_sync_s > self.watchdog_s:
            # B [frames.ArmSync] timeout_s -> [reactions.arm_watchdog] hold_position.
            self.watchdog_tripped = True
            self.log(t_s, "watchdog", f"no valid ArmSync for {t_s - self.last_sync_s:.3f} s")
            self.set_fault("command_timeout", t_s)
            self._hold(t_s)

    def next_timer_s(self) -> float:
        t = super().next_timer_s()
        if self._watchdog_armed():
            t = min(t, self.last_sync_s + self.watchdog_s + 1e-9)
        return t

    def _watchdog_armed(self) -> bool:
        # B [estop] watchdog_while_latched: "suspended" -> no trip while latched (as the wheel board).
        return (self.state is S.OPERATIONAL and not self.watchdog_tripped
                and (not self.estop_latched or self.spec.estop.watchdog_while_latched == "running"))

    def on_estop_released(self, t_s: float) -> None:
        if self.state is S.OPERATIONAL:
            self.last_sync_s = t_s   # after_release = "operational": one timeout from the release

    def fatal_mask(self) -> int:
        # A joint that cannot follow its reference (following_error) or does not move at all
        # (joint_stalled) is a hardware problem: the node goes to FAULT and the arm holds.
        return self._m_ferr | self._m_stall

    def active_fault_mask(self, t_s: float) -> int:
        q, r, lim = self.joints.q, self.joints.q_ref, self.following_error_max_rad
        if any(abs(r[j] - q[j]) > lim for j in range(self.n)):
            return self._m_ferr | self._m_stall
        return 0

    def clear_fault_bits(self, mask: int, t_s: float) -> None:
        super().clear_fault_bits(mask, t_s)
        if mask & self._m_ferr:
            self._ferr = [False] * self.n
        if mask & self._m_stall:
            self._stall = [False] * self.n

    # -- supervision (at the JointState rate) ---------------------------------------------------
    def _supervise(self, t_s: float) -> None:
        jt = self.joints
        q, qd, r = jt.q, jt.qd, jt.q_ref
        lim = self.following_error_max_rad
        if self.state is not S.BOOT:
            for j in range(self.n):
                e = r[j] - q[j]
                if e > lim or e < -lim:
                    if not self._ferr[j]:
                        self._ferr[j] = True
                        self.log(t_s, "following_error", f"joint {j + 1}: {e:+.4f} rad")
                    if -self._v_res < qd[j] < self._v_res:
                        self._stall[j] = True
            if True in self._stall:
                self.set_fault("joint_stalled", t_s)
            if True in self._ferr:
                self.set_fault("following_error", t_s)
        if True in self._vel_flag or True in self._acc_flag:
            ip = self.interpolator
            changed = False
            for j in range(self.n):
                if (self._vel_flag[j] or self._acc_flag[j]) and ip.caught_up(j, t_s, self.period_s):
                    if self._vel_flag[j] and not self._vel_hit[j]:
                        self._vel_flag[j] = False
                        changed = True
                    if self._acc_flag[j] and not self._acc_hit[j]:
                        self._acc_flag[j] = False
                        changed = True
            if changed:
                self._update_limit_faults(t_s)

    # -- feedback -------------------------------------------------------------------------------
    def arm_mode(self) -> ArmMode:
        if self.estop_latched:
            return ArmMode.ESTOP
        if self.state is not S.OPERATIONAL:
            return ArmMode.DISABLED
        return ArmMode.HOLDING if self.holding else ArmMode.POSITION

    def joint_status(self, j: int) -> int:
        st = 0
        if self._pos_clamped[j] or self._vel_flag[j] or self._acc_flag[j]:
            st |= self._jb_clamped
        if self._ferr[j]:
            st |= self._jb_ferr
        if self._stall[j]:
            st |= self._jb_stalled
        if self.joints.v_ref[j] != 0.0 or abs(self.joints.qd[j]) >= self._v_res:
            st |= self._jb_motion
        return st

    def _joint_states(self, t_s: float) -> list[JointState]:
        self._supervise(t_s)
        jt = self.joints
        q, qd = jt.q, jt.qd
        q_lo, q_hi = self._sig_q.minimum, self._sig_q.maximum     # D JointState signal ranges
        v_lo, v_hi = self._sig_v.minimum, self._sig_v.maximum
        i_lo, i_hi = self._sig_i.minimum, self._sig_i.maximum
        out = []
        for j in range(self.n):
            x, v, i = q[j], qd[j], jt.current_a(j)
            out.append(JointState(j + 1, q_lo if x < q_lo else q_hi if x > q_hi else x,
                                  v_lo if v < v_lo else v_hi if v > v_hi else v,
                                  i_lo if i < i_lo else i_hi if i > i_hi else i, self.joint_status(j)))
        return out

    def temperature_c(self) -> float:
        th = self.spec.robot.thermal   # robot.toml [thermal]: ambient plus a rise with I^2
        return th.ambient_c + th.rise_c_per_a2 * sum(self.joints.current_a(j) ** 2 for j in range(self.n))

    def _status_msg(self, t_s: float) -> ArmStatus:
        w_sync, w_crc, w_seq = self._wraps
        ts = self._temp_sig
        return ArmStatus(self.arm_mode(), self.faults, self.applied_set_id, self.sync_rejects % w_sync,
                         self.rx.e2e_crc_errors % w_crc, self.rx.e2e_seq_errors % w_seq,
                         int(round(_sat(self.temperature_c(), ts.minimum, ts.maximum))))
