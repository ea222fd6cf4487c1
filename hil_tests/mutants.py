"""A catalogue of deliberate defects (mutants) in the bridge core and the boards' firmware
emulation, to measure what the HIL suites catch (issue 13). Each is a small monkeypatch with one
category (timing, latching, limits, units, e2e, sets, health); :meth:`Mutant.applied` applies it
for the duration of a ``with`` block. ``ammr mutants`` runs the lockstep HIL suites once per
mutant in a fresh process (``AMMR_MUTANT=name``, applied by the HIL plugin at start) and reports
each as killed (a test failed) or survived.

The patches reach into private attributes of the classes they break, on purpose: a mutant is a
defect planted in that code. When the code changes, a mutant that no longer applies raises at
``applied()`` (``MutantError``), so a stale catalogue fails loudly instead of surviving quietly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from ammr.errors import ConfigError

__all__ = ["Mutant", "MUTANTS", "MutantError", "by_name"]


class MutantError(ConfigError):
    """A mutant that does not apply to this code (its target was renamed or removed)."""


@dataclass(frozen=True)
class Mutant:
    name: str
    category: str
    description: str
    install: Callable[[contextlib.ExitStack], None]

    @contextlib.contextmanager
    def applied(self) -> Iterator["Mutant"]:
        with contextlib.ExitStack() as stack:
            try:
                self.install(stack)
            except (AttributeError, KeyError, TypeError) as exc:
                raise MutantError(f"mutant {self.name} does not apply: {exc}") from exc
            yield self


def _patch(stack: contextlib.ExitStack, owner: object, name: str, value: object) -> None:
    if not hasattr(owner, name):
        raise AttributeError(f"{getattr(owner, '__name__', owner)!r} has no attribute {name!r}")
    old = owner.__dict__[name] if name in getattr(owner, "__dict__", {}) else getattr(owner, name)
    setattr(owner, name, value)
    stack.callback(setattr, owner, name, old)


def _after_init(stack: contextlib.ExitStack, cls: type, fn: Callable[[object], None]) -> None:
    """Run ``fn(self)`` after ``cls.__init__``."""
    init = cls.__init__

    def patched(self, *a, **kw):
        init(self, *a, **kw)
        fn(self)

    _patch(stack, cls, "__init__", patched)


def _wrap(stack: contextlib.ExitStack, cls: type, name: str,
          make: Callable[[Callable[..., object]], Callable[..., object]]) -> None:
    _patch(stack, cls, name, make(getattr(cls, name)))


# -- the defects -----------------------------------------------------------------------------

def _euler_odometry(s):
    from ammr.bridge.core import BridgeCore

    _after_init(s, BridgeCore, lambda self: setattr(self.odometry, "method", "euler"))


def _wheel_watchdog_2x(s):
    from ammr.plant_models.firmware.wheel import WheelBoard

    _after_init(s, WheelBoard, lambda self: setattr(self, "watchdog_s", 2 * self.watchdog_s))


def _arm_watchdog_2x(s):
    from ammr.plant_models.firmware.arm import ArmBoard

    _after_init(s, ArmBoard, lambda self: setattr(self, "watchdog_s", 2 * self.watchdog_s))


def _set_id_constant(s):
    from ammr.bridge.core import BridgeCore

    def make(orig):
        def arm_commands(self, t, dt):
            self._set_id = self._set_id_modulus - 1      # so every set goes out as set 0
            return orig(self, t, dt)
        return arm_commands

    _wrap(s, BridgeCore, "_arm_commands", make)


def _estop_self_release(s):
    from ammr.plant_models.firmware.base import FirmwareNode

    def make_engage(orig):
        def engage(self, t_s, why):
            if not self.estop_latched:
                self._mut_estop_t = t_s
            orig(self, t_s, why)
        return engage

    def make_time(orig):
        def on_time(self, t_s):
            orig(self, t_s)
            if self.estop_latched and t_s - getattr(self, "_mut_estop_t", t_s) > 1.0:
                self.estop_latched = False
                self.clear_fault_bits(self.fault_mask("estop"), t_s)
        return on_time

    _wrap(s, FirmwareNode, "engage_estop", make_engage)
    _wrap(s, FirmwareNode, "on_time", make_time)


def _wheel_no_clamp(s):
    from ammr.plant_models.firmware.wheel import WheelBoard

    _after_init(s, WheelBoard, lambda self: setattr(
        self, "limits", dataclasses.replace(self.limits, speed_max_rad_s=1e9)))


def _dose_x10(s):
    from ammr.plant_models.firmware.sensor import SensorBoard

    _after_init(s, SensorBoard, lambda self: setattr(self, "_q_rate", lambda v, q=self._q_rate: q(10.0 * v)))


def _bridge_never_loses_node(s):
    from ammr.bridge.core import BridgeCore

    _patch(s, BridgeCore, "_check_nodes", lambda self, t: None)


def _bridge_hb_timeout_3x(s):
    from ammr.bridge.core import BridgeCore

    _after_init(s, BridgeCore, lambda self: setattr(self, "_hb_timeout_s", 3 * self._hb_timeout_s))


def _board_ignores_alive_counter(s):
    from ammr.plant_models.firmware.base import FirmwareNode

    def make(orig):
        def on_frame(self, frame):
            fs = self.spec.by_id.get(frame.arbitration_id)
            if fs is not None and fs.has_e2e:
                self.codec.reset_e2e([fs.name])      # every frame is a first one: repeats accepted
            orig(self, frame)
        return on_frame

    _wrap(s, FirmwareNode, "on_frame", make)


def _arm_applies_torn_sets(s):
    from ammr.plant_models.firmware.arm import ArmBoard

    def make(orig):
        def sync(self, msg, t_s):
            for j in range(self.n):
                if msg.joint_mask >> j & 1:
                    self._pend_set[j] = msg.set_id    # whatever is pending counts as this set
                    self._pend_t[j] = t_s
            orig(self, msg, t_s)
        return sync

    _wrap(s, ArmBoard, "_sync", make)


def _enable_clears_estop(s):
    from ammr.plant_models.firmware.base import FirmwareNode
    from ammr.protocol.messages import RequestedMode

    def make(orig):
        def on_mode_request(self, mode, t_s):
            if mode == RequestedMode.ENABLE:
                self.estop_latched = False
            orig(self, mode, t_s)
        return on_mode_request

    _wrap(s, FirmwareNode, "on_mode_request", make)


def _arm_no_position_limit(s):
    from ammr.plant_models.firmware.arm import ArmBoard

    def fn(self):
        self._jlim = [(-1e9, 1e9, *rest) for _, _, *rest in self._jlim]
        self.interpolator.lo = [-1e9] * self.n
        self.interpolator.hi = [1e9] * self.n

    _after_init(s, ArmBoard, fn)


def _bridge_wheel_scale_5pct(s):
    from ammr.bridge.core import BridgeCore

    def fn(self):
        self.mecanum = types.SimpleNamespace(wheel_matrix=self.mecanum.wheel_matrix * 1.05)

    _after_init(s, BridgeCore, fn)


def _estop_sent_once(s):
    from ammr.bridge.core import BridgeCore

    def make(orig):
        def estop(self, *, t_s, **kw):
            n = len(self._outbox)
            orig(self, t_s=t_s, **kw)
            del self._outbox[n + 1:]                 # one EStop frame instead of [frames.EStop] repeat
        return estop

    _wrap(s, BridgeCore, "estop", make)


def _estop_never_reasserted(s):
    from ammr.bridge.core import BridgeCore

    def make(orig):
        def reassert(self, t, why):
            eng = self._engage
            eng["next"] = t + 0.25                   # it notices, as before, but sends nothing
        return reassert

    _wrap(s, BridgeCore, "_reassert_estop", make)


def _arm_accel_flag_off(s):
    from ammr.plant_models.firmware.arm import ArmBoard

    def fn(self):
        self._jlim = [(lo, hi, v, vt, 1e9) for lo, hi, v, vt, _ in self._jlim]

    _after_init(s, ArmBoard, fn)


def _wheel_watchdog_off_after_estop_release(s):
    from ammr.plant_models.firmware.wheel import WheelBoard

    def make(orig):
        def released(self, t_s):
            orig(self, t_s)
            self.last_cmd_s = None                   # the watchdog never re-arms until the next command
        return released

    _wrap(s, WheelBoard, "on_estop_released", make)
    _wrap(s, WheelBoard, "on_state_change", lambda orig: (
        lambda self, old, new, t_s: (orig(self, old, new, t_s), setattr(self, "last_cmd_s", None)
                                     if new.name == "OPERATIONAL" else None)[0]))


MUTANTS: tuple[Mutant, ...] = (
    Mutant("euler_odometry", "units", "the bridge integrates odometry with Euler steps", _euler_odometry),
    Mutant("wheel_watchdog_2x", "timing", "the wheel board's command watchdog is twice the spec's", _wheel_watchdog_2x),
    Mutant("arm_watchdog_2x", "timing", "the arm board's command watchdog is twice the spec's", _arm_watchdog_2x),
    Mutant("set_id_constant", "sets", "the bridge's set_id never changes", _set_id_constant),
    Mutant("estop_self_release", "latching", "a board's e-stop releases itself after 1 s", _estop_self_release),
    Mutant("enable_clears_estop", "latching", "an enable releases a board's latched e-stop", _enable_clears_estop),
    Mutant("wheel_no_clamp", "limits", "the wheel board applies speeds above its limit, unclamped and unflagged",
           _wheel_no_clamp),
    Mutant("arm_no_position_limit", "limits", "the arm board does not clamp targets to the joint limits",
           _arm_no_position_limit),
    Mutant("arm_accel_flag_off", "limits", "the arm board never flags acceleration_clamped", _arm_accel_flag_off),
    Mutant("dose_x10", "units", "the sensor board's dose rate is 10x the detector's", _dose_x10),
    Mutant("bridge_wheel_scale_5pct", "units", "the bridge's wheel speeds are 5 % high (a wrong radius)",
           _bridge_wheel_scale_5pct),
    Mutant("bridge_never_loses_node", "health", "the bridge never declares a board lost", _bridge_never_loses_node),
    Mutant("bridge_hb_timeout_3x", "health", "the bridge declares a board lost after 3x the heartbeat timeout",
           _bridge_hb_timeout_3x),
    Mutant("board_ignores_alive_counter", "e2e", "the boards accept repeated/stale alive counters",
           _board_ignores_alive_counter),
    Mutant("arm_applies_torn_sets", "sets", "the arm board applies a sync with targets of other sets",
           _arm_applies_torn_sets),
    Mutant("estop_never_reasserted", "latching", "the bridge never re-sends an e-stop in force to a board that "
           "reports it unlatched (rebooted, or every copy lost)", _estop_never_reasserted),
    Mutant("estop_sent_once", "e2e", "the bridge sends one EStop frame, not [frames.EStop] repeat",
           _estop_sent_once),
    Mutant("wheel_watchdog_unarmed_on_enable", "timing", "the wheel watchdog is not armed by an enable "
           "(only by the first command)", _wheel_watchdog_off_after_estop_release),
)


def by_name(name: str) -> Mutant:
    for m in MUTANTS:
        if m.name == name:
            return m
    raise MutantError(f"unknown mutant {name!r} (mutants: {', '.join(m.name for m in MUTANTS)})")
