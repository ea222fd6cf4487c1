"""The wheel board: four velocity-controlled drives, their encoders, the command watchdog.

Behaviour, each from the spec:
- WheelCommand (E2E checked by the base class) sets the four speed targets while the node is
  OPERATIONAL and no e-stop is latched; each target beyond ``[limits.wheels] speed_max_rad_s`` is
  clamped and the ``speed_clamped`` fault bit is set (it clears with the next command that needs
  no clamping). The board slews its setpoints at ``accel_max_rad_s2``. A WheelCommand with a
  speed outside the DBC range (+-32 rad/s) is rejected whole by the decoder and counted as a
  decode error (behaviour.toml "Receiving"), never clamped.
- Command watchdog (``[frames.WheelCommand] timeout_s``, ``[reactions.wheel_watchdog]``): no valid
  command for the timeout -> setpoints ramp to zero at ``stop_decel_rad_s2``, fault
  ``command_timeout``, drive mode STOPPING; the next valid command clears the fault and resumes.
- E-stop (``[estop]``), host heartbeat loss, disable and FAULT: ramp to zero at the stop
  deceleration; drive mode ESTOP / DISABLED. While the e-stop is latched the command watchdog
  is suspended (``[estop] watchdog_while_latched``), as on the arm board.
- Wheels by name: the world numbers its wheels in ``robot.toml`` ``wheel_order``; each frame's
  ``*_fl``/``*_fr``/``*_rr``/``*_rl`` signal carries the wheel its name says (``Spec.wheel_fields``).
- Feedback (``[frames.*] period_s``): WheelSpeeds (from encoder deltas over the period, as the
  firmware computes them) and WheelEncoders every 10 ms, WheelStatus and WheelCurrents every 100 ms.
- Drive protection (robot.toml [base.drive], [base.battery]): a current above ``overcurrent_a``
  for ``overcurrent_time_s`` is the fatal fault ``overcurrent``; a bus voltage below
  ``undervoltage_v`` sets ``undervoltage``.
"""

from __future__ import annotations

import operator

from ammr.firmware_spec.spec import Spec
from ammr.plant_models.firmware.base import FirmwareNode, NodeState, signal_modulus
from ammr.plant_models.physics.world import World
from ammr.protocol.messages import DriveMode, WheelCommand, WheelCurrents, WheelEncoders, WheelSpeeds, WheelStatus

__all__ = ["WheelBoard"]

S = NodeState


def _sat(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class WheelBoard(FirmwareNode):
    def __init__(self, spec: Spec, world: World, *, t0_s: float = 0.0) -> None:
        self.world = world
        self.limits = spec.wheel_limits
        self.cmd_frame = spec.frame("WheelCommand")
        self.watchdog_s = self.cmd_frame.timeout_s
        self._speeds_sig = spec.frame("WheelSpeeds").payload_signals
        self._current_sig = spec.frame("WheelCurrents").payload_signals
        # The world numbers the wheels in robot.toml wheel_order; the frames name them.
        self._command_targets = operator.attrgetter(*spec.wheel_fields("WheelCommand"))
        self._to_speeds = operator.itemgetter(*spec.wheel_positions("WheelSpeeds"))
        self._to_counts = operator.itemgetter(*spec.wheel_positions("WheelEncoders"))
        self._to_currents = operator.itemgetter(*spec.wheel_positions("WheelCurrents"))
        self._status = st = spec.frame("WheelStatus")
        # D WheelStatus: the error counts wrap at their signals' width; voltage and temperature
        # saturate at their signals' range.
        self._crc_wrap = signal_modulus(st.signal("e2e_crc_errors"))
        self._seq_wrap = signal_modulus(st.signal("e2e_seq_errors"))
        self._volt_sig, self._temp_sig = st.signal("bus_voltage_v"), st.signal("temperature_c")
        super().__init__(spec, "wheel", t0_s=t0_s)

    # -- lifecycle ------------------------------------------------------------------------------
    def on_boot(self, t_s: float) -> None:
        self.last_cmd_s: float | None = None
        self.watchdog_tripped = False
        self.command_rad_s = [0.0] * 4
        self._over_since_s: float | None = None
        self._last_counts: list[int] | None = None
        self._last_counts_t: float | None = None
        self._measured = [0.0] * 4
        # Stagger the board's frames (as real firmware timers are not aligned with the host's).
        self.add_periodic_frame("WheelEncoders", self._encoders, t_s, 0.0011)
        self.add_periodic_frame("WheelSpeeds", self._speeds, t_s, 0.0011)
        self.add_periodic_frame("WheelStatus", self._status_msg, t_s, 0.0031)
        self.add_periodic_frame("WheelCurrents", self._currents, t_s, 0.0033)
        self._stop(t_s)

    # -- commands -------------------------------------------------------------------------------
    def handle(self, msg, t_s: float) -> None:
        if msg.__class__ is WheelCommand:
            self._command(msg, t_s)
        else:
            super().handle(msg, t_s)

    def _command(self, msg: WheelCommand, t_s: float) -> None:
        if self.state != S.OPERATIONAL or self.estop_latched:
            self.refuse(t_s, f"WheelCommand ignored in state {self.state.name.lower()}"
                        + (" (e-stop latched)" if self.estop_latched else ""))
            return
        vmax = self.limits.speed_max_rad_s
        raw = self._command_targets(msg)   # in wheel order
        clamped = [_sat(v, -vmax, vmax) for v in raw]
        if clamped != list(raw):
            self.set_fault("speed_clamped", t_s)
        else:
            self.clear_fault("speed_clamped", t_s)
        self.last_cmd_s = t_s
        if self.watchdog_tripped:
            # [reactions.wheel_watchdog] resume = on_valid_command
            self.watchdog_tripped = False
            self.clear_fault("command_timeout", t_s)
            self.log(t_s, "watchdog_resume")
        self.command_rad_s = clamped
        w = self.world.wheels
        w.target_rad_s = list(clamped)
        w.slew_rad_s2 = self.limits.accel_max_rad_s2

    def _stop(self, t_s: float) -> None:
        w = self.world.wheels
        w.target_rad_s = [0.0] * 4
        w.slew_rad_s2 = self.limits.stop_decel_rad_s2

    def on_state_change(self, old, new, t_s: float) -> None:
        if new != S.OPERATIONAL:
            self._stop(t_s)
        if new == S.OPERATIONAL:
            # A fresh enable starts the watchdog clock: the host has one timeout to send a command.
            self.last_cmd_s = t_s
            self.watchdog_tripped = False
            self.clear_fault("host_lost", t_s)

    def on_estop(self, t_s: float) -> None:
        self._stop(t_s)

    def on_estop_released(self, t_s: float) -> None:
        if self.state == S.OPERATIONAL:
            # after_release = "operational": the host has one timeout from the release to command.
            self.last_cmd_s = t_s

    def _watchdog_armed(self) -> bool:
        # behaviour.toml [estop] watchdog_while_latched: "suspended" -> no trip while latched.
        return (self.state == S.OPERATIONAL and not self.watchdog_tripped and self.last_cmd_s is not None
                and (not self.estop_latched or self.spec.estop.watchdog_while_latched == "running"))

    def on_host_lost(self, t_s: float) -> None:
        self._stop(t_s)

    # -- time -----------------------------------------------------------------------------------
    def on_time(self, t_s: float) -> None:
        super().on_time(t_s)
        last = self.last_cmd_s
        if self._watchdog_armed() and last is not None and t_s - last > self.watchdog_s:
            self.watchdog_tripped = True
            self.set_fault("command_timeout", t_s)
            self.log(t_s, "watchdog", f"no valid WheelCommand for {t_s - last:.3f} s")
            self._stop(t_s)
        # Drive protection, evaluated whenever the board runs.
        cur = self.world.wheels.current_a
        peak = max(abs(c) for c in cur)
        d = self.world.robot.drive
        if peak > d.overcurrent_a:
            if self._over_since_s is None:
                self._over_since_s = t_s
            elif t_s - self._over_since_s >= d.overcurrent_time_s:
                self.set_fault("overcurrent", t_s)
                self._stop(t_s)
        else:
            self._over_since_s = None
        if self.world.battery_voltage_v() < self.world.robot.battery.undervoltage_v:
            self.set_fault("undervoltage", t_s)

    def next_timer_s(self) -> float:
        t = super().next_timer_s()
        last = self.last_cmd_s
        if self._watchdog_armed() and last is not None:
            t = min(t, last + self.watchdog_s + 1e-9)
        return t

    def fatal_mask(self) -> int:
        return self.fault_mask("overcurrent") | self.fault_mask("encoder")

    # -- feedback -------------------------------------------------------------------------------
    def drive_mode(self) -> DriveMode:
        if self.estop_latched:
            return DriveMode.ESTOP
        if self.state != S.OPERATIONAL:
            return DriveMode.DISABLED
        return DriveMode.STOPPING if self.watchdog_tripped else DriveMode.VELOCITY

    def _encoders(self, t_s: float) -> WheelEncoders:
        counts = self.world.wheels.counts()
        # The measured speed is the encoder delta over the last period, as the firmware computes it.
        last_t = self._last_counts_t
        if self._last_counts is not None and last_t is not None and t_s > last_t:
            mod = self.world.wheels.counter_modulus
            dt = t_s - last_t
            k = self.world.wheels.rad_per_count / dt
            self._measured = [(((c - p + mod // 2) % mod) - mod // 2) * k for c, p in zip(counts, self._last_counts)]
        self._last_counts, self._last_counts_t = counts, t_s
        return WheelEncoders(*self._to_counts(counts))

    def _speeds(self, t_s: float) -> WheelSpeeds:
        s = self._speeds_sig[0]
        return WheelSpeeds(*self._to_speeds([round(_sat(v, s.minimum, s.maximum), 3) for v in self._measured]))

    def _currents(self, t_s: float) -> WheelCurrents:
        s = self._current_sig[0]
        return WheelCurrents(*self._to_currents([round(_sat(c, s.minimum, s.maximum), 3)
                                                 for c in self.world.wheels.current_a]))

    def _status_msg(self, t_s: float) -> WheelStatus:
        v = self.world.battery_voltage_v()
        vs, ts = self._volt_sig, self._temp_sig
        return WheelStatus(self.drive_mode(), self.faults, round(_sat(v, vs.minimum, vs.maximum), 2),
                           int(round(_sat(self.temperature_c(), ts.minimum, ts.maximum))),
                           self.rx.e2e_crc_errors % self._crc_wrap, self.rx.e2e_seq_errors % self._seq_wrap)

    def temperature_c(self) -> float:
        th = self.spec.robot.thermal   # robot.toml [thermal]: ambient plus a rise with I^2
        return th.ambient_c + th.rise_c_per_a2 * sum(c * c for c in self.world.wheels.current_a)
