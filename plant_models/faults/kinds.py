"""The fault kinds, as a table: one class per kind, registered in :data:`KIND_TABLE`.

A kind declares its parameters (``params``, names from :data:`~.model.PARAMS_BY_NAME`),
whether it may end after a number of affected frames (``counted``) or is instantaneous, and
implements:

- ``check_params(fault, where)``: its own rules on the parameters, without a spec;
- ``check_target(spec, fault)``: its target (and target-dependent parameters) against a spec;
- ``frame_target(spec, fault)``: True if it acts on frames (frame matching, start by frame count);
- ``resolve(inj, a)``: bind an armed fault to what it acts on (IDs, a frame function, a plant node,
  a wheel or joint slot); raise :class:`~ammr.errors.InputError` if the plant lacks the hook;
- ``apply(inj, a, t_s) -> detail`` and ``unapply(inj, a, t_s)``: start and end it, through the
  explicit fault hooks the plant offers (``FirmwareNode.set_silenced`` / ``set_frozen_counter`` /
  ``set_deaf`` / ``reset``, ``RobotPlant.set_encoder_stuck`` / ``set_joint_stalled``,
  ``SimBus.set_bus_off``) -- never by patching the plant's methods;
- ``describe(a) -> str``: what it does, for the start event's detail.

Adding a kind is a class here plus its row in ``docs/faults.md`` (the parser, the scenario
loader, the validation and the injector read this table).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, ClassVar

from ammr.errors import InputError, ProtocolError
from ammr.firmware_spec.spec import Spec
from ammr.plant_models.faults.targets import frames_of, is_node, joint_of, node_of, wheel_names, wheel_of
from ammr.protocol.codec import Codec
from ammr.protocol.frame import Frame

if TYPE_CHECKING:
    from ammr.plant_models.faults.injector import Armed, FaultInjector
    from ammr.plant_models.faults.model import Fault

__all__ = ["FaultKind", "KIND_TABLE", "KINDS", "FRAME_KINDS", "NODE_KINDS", "PHYSICS_KINDS", "PARAMS",
           "CounterWriter"]

FrameFn = Callable[[float, str, Frame], list[Frame]]


def drop_all(t_s: float, sender: str, fr: Frame) -> list[Frame]:
    return []


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


class CounterWriter:
    """Reads and rewrites the alive counter of protected frames with the codec (its decoder finds
    the counter, its encoder writes the counter and the CRC): one writer of the E2E layout.

    Its own :class:`~ammr.protocol.codec.Codec` forgets the sequence before every frame, so a
    frozen or repeated counter is read like any other. A frame the codec rejects (bad CRC, a
    value out of range) is left as it is."""

    def __init__(self, spec: Spec) -> None:
        self.spec = spec
        self.codec = Codec(spec)

    def _decode(self, fr: Frame) -> tuple[object, str] | None:
        fs = self.spec.by_id.get(fr.arbitration_id)
        if fs is None or not fs.has_e2e:
            return None
        self.codec.reset_e2e([fs.name])
        try:
            return self.codec.decode(fr.arbitration_id, fr.data), fs.name
        except ProtocolError:
            return None

    def counter(self, fr: Frame) -> int | None:
        """The alive counter ``fr`` carries (None: not a valid protected frame)."""
        got = self._decode(fr)
        return None if got is None else self.codec.checkers[got[1]].last_counter

    def with_counter(self, fr: Frame, value: int) -> Frame:
        """``fr`` with alive counter ``value`` and the CRC over it (valid but stale)."""
        got = self._decode(fr)
        if got is None:
            return fr
        _, data = self.codec.encode(got[0], counter=value)
        return fr._replace(data=data)


class FaultKind:
    """Base of the kinds (see the module docstring)."""

    name: ClassVar[str]
    params: ClassVar[tuple[str, ...]] = ()  # names of model.PARAMS_BY_NAME
    target_doc: ClassVar[str] = ""
    counted: ClassVar[bool] = False
    instantaneous: ClassVar[bool] = False

    def check_params(self, fault: Fault, where: str) -> None:
        pass

    def frame_target(self, spec: Spec, fault: Fault) -> bool:
        return False

    def check_target(self, spec: Spec, fault: Fault) -> None:
        node_of(spec, fault.target)

    def resolve(self, inj: FaultInjector, a: Armed) -> None:
        a.node = node_of(inj.spec, a.fault.target)
        a.local = inj.plant_node(a.node)

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        raise NotImplementedError

    def unapply(self, inj: FaultInjector, a: Armed, t_s: float) -> None:
        pass

    def describe(self, a: Armed) -> str:
        """Extra detail of a frame fault's start (after the frames it matches)."""
        return ""


# ---------------------------------------------------------------------------------------------
# Frame kinds: act on the frames an endpoint sends

_FRAME_PARAMS = ("sender", "probability", "seed")


class FrameKind(FaultKind):
    params: ClassVar[tuple[str, ...]] = _FRAME_PARAMS
    target_doc = "frame name/family/ID, ``*``"
    counted = True

    def frame_target(self, spec: Spec, fault: Fault) -> bool:
        return True

    def check_target(self, spec: Spec, fault: Fault) -> None:
        frames_of(spec, fault.target)

    def resolve(self, inj: FaultInjector, a: Armed) -> None:
        ids = frames_of(inj.spec, a.fault.target)
        a.ids = None if ids is None else frozenset(ids)
        a.frame_fn = self.frame_function(inj, a)

    def frame_function(self, inj: FaultInjector, a: Armed) -> FrameFn:
        raise NotImplementedError

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        return inj.frame_detail(a)


class Drop(FrameKind):
    name = "drop"

    def frame_function(self, inj: FaultInjector, a: Armed) -> FrameFn:
        return drop_all


class Delay(FrameKind):
    name = "delay"
    params = _FRAME_PARAMS + ("delay_s",)

    def check_params(self, fault: Fault, where: str) -> None:
        if fault.delay_s is None:
            raise InputError(f"{where}: delay needs delay_s", field="delay_s", value=None)
        if fault.delay_s == 0:
            raise InputError(f"{where}: delay_s = {fault.delay_s!r} must be a time > 0 s", field="delay_s",
                             value=fault.delay_s)

    def frame_function(self, inj: FaultInjector, a: Armed) -> FrameFn:
        d = a.fault.delay_s
        assert d is not None

        def delay(t_s: float, sender: str, fr: Frame) -> list[Frame]:
            inj.hold(t_s + d, sender, fr, ordered=True)
            return []

        return delay

    def describe(self, a: Armed) -> str:
        return f", by {a.fault.delay_s:g} s"


class Duplicate(FrameKind):
    name = "duplicate"
    params = _FRAME_PARAMS + ("copies", "delay_s")

    def frame_function(self, inj: FaultInjector, a: Armed) -> FrameFn:
        n, d = a.fault.copies or 1, a.fault.delay_s or 0.0

        def duplicate(t_s: float, sender: str, fr: Frame) -> list[Frame]:
            if d > 0:
                for _ in range(n):
                    inj.hold(t_s + d, sender, fr)
                return [fr]
            return [fr] * (n + 1)

        return duplicate

    def describe(self, a: Armed) -> str:
        n = a.fault.copies or 1
        return f", {n} extra cop{'y' if n == 1 else 'ies'}"


class Corrupt(FrameKind):
    name = "corrupt"
    params = _FRAME_PARAMS + ("byte", "mask")

    def frame_function(self, inj: FaultInjector, a: Armed) -> FrameFn:
        byte = a.fault.byte
        mask = a.fault.mask if a.fault.mask is not None else 0x01

        def corrupt(t_s: float, sender: str, fr: Frame) -> list[Frame]:
            data = bytearray(fr.data)
            if not data:
                return [fr]
            i = byte if byte is not None and byte < len(data) else len(data) - 1
            data[i] ^= mask
            return [fr._replace(data=bytes(data))]

        return corrupt

    def describe(self, a: Armed) -> str:
        f = a.fault
        return f", {'last byte' if f.byte is None else f'byte {f.byte}'} ^= 0x{f.mask or 1:02X}"


# ---------------------------------------------------------------------------------------------
# Node kinds: act on a board (through its fault hooks) or on everything a node sends

class FreezeCounter(FaultKind):
    """On a node: its heartbeat keeps one counter (the board's hook, or its frames rewritten if
    the node is not in the plant). On an E2E frame: the counter is rewritten, the CRC recomputed."""

    name = "freeze_counter"
    params = ("sender", "value")
    target_doc = "node (heartbeat) or E2E frame"
    counted = True

    def frame_target(self, spec: Spec, fault: Fault) -> bool:
        return not is_node(spec, fault.target)

    def _check_value(self, spec: Spec, fault: Fault, where: str) -> None:
        if fault.value is not None and fault.value >= spec.e2e.counter_modulus:
            raise InputError(f"freeze_counter:{where}: value = {fault.value} must be 0..{spec.e2e.counter_modulus - 1}",
                             field="value", value=fault.value)

    def check_target(self, spec: Spec, fault: Fault) -> None:
        if not self.frame_target(spec, fault):
            self._check_value(spec, fault, node_of(spec, fault.target))
            return
        ids = frames_of(spec, fault.target)
        for fid in ids if ids is not None else spec.by_id:
            fs = spec.by_id.get(fid)
            if fs is None or not fs.has_e2e:
                raise InputError(f"freeze_counter:{fault.target}: 0x{fid:03X} "
                                 f"({fs.name if fs else 'not in the spec'}) has no E2E alive counter",
                                 field="target", value=fault.target)
        self._check_value(spec, fault, fault.target)

    def _rewrite(self, inj: FaultInjector, a: Armed) -> FrameFn:
        writer = inj.counter_writer

        def freeze(t_s: float, sender: str, fr: Frame) -> list[Frame]:
            return [writer.with_counter(fr, a.frozen.get(fr.arbitration_id, 0))]

        return freeze

    def resolve(self, inj: FaultInjector, a: Armed) -> None:
        spec = inj.spec
        if self.frame_target(spec, a.fault):
            ids = frames_of(spec, a.fault.target)
            a.ids = None if ids is None else frozenset(ids)
            a.frame_fn = self._rewrite(inj, a)
            return
        super().resolve(inj, a)
        assert a.node is not None
        a.ids = frozenset((spec.frame(spec.nodes[a.node].heartbeat).frame_id,))
        if a.local is None:
            a.frame_fn = self._rewrite(inj, a)  # a node outside the plant (the host): rewrite its heartbeat
        # else: watched (the last counter it sent), not rewritten: the board's hook keeps the counter

    def watches(self, a: Armed) -> bool:
        """It needs the last counter seen (no value given) before it starts."""
        return a.ids is not None and a.value is None

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        if a.frame_fn is not None:
            assert a.ids is not None
            a.frozen = {fid: (a.value if a.value is not None else a.last_counter.get(fid, 0)) for fid in a.ids}
            return inj.frame_detail(a)
        if a.value is None:
            a.value = next(iter(a.last_counter.values()), 0)  # the last counter it sent
        a.local.set_frozen_counter(a.value)
        return f"node {a.node} heartbeat counter frozen at {a.value}"

    def unapply(self, inj: FaultInjector, a: Armed, t_s: float) -> None:
        if a.frame_fn is None:
            others = [b for b in inj.live() if b is not a and b.active and b.kind is self and b.node == a.node
                      and b.frame_fn is None]
            a.local.set_frozen_counter(others[-1].value if others else None)

    def describe(self, a: Armed) -> str:
        return f", counter frozen at {', '.join(map(str, sorted(set(a.frozen.values()))))}"


class Silence(FaultKind):
    name = "silence"
    target_doc = "node"

    def resolve(self, inj: FaultInjector, a: Armed) -> None:
        super().resolve(inj, a)
        if a.local is None:  # a node outside the plant (the host): drop everything it sends
            a.ids, a.frame_fn, a.sender = None, drop_all, a.node

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        if a.frame_fn is not None:
            return inj.frame_detail(a)
        a.local.set_silenced(inj.flag(("silence", a.node), True))
        return f"node {a.node} silent"

    def unapply(self, inj: FaultInjector, a: Armed, t_s: float) -> None:
        if a.local is not None:
            a.local.set_silenced(inj.flag(("silence", a.node), False))


class BusOff(FaultKind):
    name = "bus_off"
    target_doc = "node"

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        node = a.node
        until = a.t_end if a.t_end is not None else math.inf
        buses = [b for b in inj.sim_buses.values() if node in b.ports]
        if buses:
            for b in buses:
                b.set_bus_off(node, until)
            return f"node {node} bus-off on {', '.join(b.name for b in buses)}"
        # No simulated controller (realtime runner): drop what it sends, ignore what it receives.
        a.emulated = True
        a.ids, a.frame_fn, a.sender = None, drop_all, node
        if a.local is not None:
            a.local.set_deaf(inj.flag(("deaf", node), True))
        return f"node {node} bus-off (emulated: frames dropped, reception ignored)"

    def unapply(self, inj: FaultInjector, a: Armed, t_s: float) -> None:
        node = a.node
        if a.emulated:
            if a.local is not None:
                a.local.set_deaf(inj.flag(("deaf", node), False))
            a.frame_fn = None
        else:
            for b in inj.sim_buses.values():
                if node in b.ports and b.is_bus_off(node, t_s):
                    b.set_bus_off(node, t_s)  # cleared early: back on the bus now


class Reset(FaultKind):
    name = "reset"
    target_doc = "node"
    instantaneous = True

    def resolve(self, inj: FaultInjector, a: Armed) -> None:
        super().resolve(inj, a)
        if a.local is None:
            raise InputError(f"reset:{a.node}: only a node of the plant can be reset "
                             f"(plant nodes: {', '.join(inj.plant_node_names()) or 'none'})", field="target",
                             value=a.fault.target)

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        a.local.reset(t_s)
        return f"node {a.node} rebooted"


# ---------------------------------------------------------------------------------------------
# Physics kinds: act on the world through the plant's hooks

class StickEncoder(FaultKind):
    name = "stick_encoder"
    target_doc = "wheel 1..4 or fl/fr/rr/rl"

    def check_target(self, spec: Spec, fault: Fault) -> None:
        wheel_of(spec, fault.target)

    def resolve(self, inj: FaultInjector, a: Armed) -> None:
        inj.need_plant(a.fault, "set_encoder_stuck")
        a.slot = wheel_of(inj.spec, a.fault.target)

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        inj.plant.set_encoder_stuck(a.slot, inj.flag(("stuck", a.slot), True))
        return f"wheel {wheel_names(inj.spec)[a.slot]} encoder stuck"

    def unapply(self, inj: FaultInjector, a: Armed, t_s: float) -> None:
        inj.plant.set_encoder_stuck(a.slot, inj.flag(("stuck", a.slot), False))


class StallJoint(FaultKind):
    name = "stall_joint"
    target_doc = "arm joint 1..6"

    def check_target(self, spec: Spec, fault: Fault) -> None:
        joint_of(spec, fault.target)

    def resolve(self, inj: FaultInjector, a: Armed) -> None:
        inj.need_plant(a.fault, "set_joint_stalled")
        a.slot = joint_of(inj.spec, a.fault.target, inj.plant.joint_count)

    def apply(self, inj: FaultInjector, a: Armed, t_s: float) -> str:
        inj.plant.set_joint_stalled(a.slot, inj.flag(("stall", a.slot), True))
        return f"joint {a.slot + 1} stalled"

    def unapply(self, inj: FaultInjector, a: Armed, t_s: float) -> None:
        inj.plant.set_joint_stalled(a.slot, inj.flag(("stall", a.slot), False))


# ---------------------------------------------------------------------------------------------
# The table

_FRAME = (Drop(), Delay(), Duplicate(), Corrupt())
_NODE = (FreezeCounter(), Silence(), BusOff(), Reset())
_PHYSICS = (StickEncoder(), StallJoint())

#: kind name -> kind, in documentation order.
KIND_TABLE: dict[str, FaultKind] = {k.name: k for k in _FRAME + _NODE + _PHYSICS}
FRAME_KINDS = tuple(k.name for k in _FRAME)
NODE_KINDS = tuple(k.name for k in _NODE)
PHYSICS_KINDS = tuple(k.name for k in _PHYSICS)
KINDS = tuple(KIND_TABLE)
#: The parameters each kind takes (every other parameter must be left at None).
PARAMS: dict[str, tuple[str, ...]] = {name: k.params for name, k in KIND_TABLE.items()}
