"""Fault injection: scheduled faults on frames, nodes and physics, for tests and the CLI.

A :class:`Fault` says *what* (``kind``), *on what* (``target``: a frame, a node, a wheel or a
joint), *when* (``at_s`` seconds on the runner's clock, or ``after_frames`` frames of an ID) and
*for how long* (``duration_s``, or ``frames`` affected frames; neither: until cleared). A
:class:`FaultInjector` arms a list of faults against a plant, sits in a runner as a frame filter
and applies each fault at its start and undoes it at its end, logging both as
:class:`FaultEvent` so a test can assert the reaction and its deadline::

    inj = FaultInjector(plant, [Fault("drop", "WheelCommand", at_s=1.0, duration_s=0.2)]).attach(runner)
    runner.run_until(2.0)
    inj.events  # [FaultEvent(1.0, 'drop', 'WheelCommand', 'start', ...), FaultEvent(1.2, ..., 'end', ...)]

Kinds (``KINDS``):

=================  ==========================  ===================================================
kind               target                      effect while active
=================  ==========================  ===================================================
drop               frame name/family/ID, ``*``  matching frames vanish (``probability``, ``seed``)
delay              frame                        matching frames are held ``delay_s`` then sent
duplicate          frame                        ``copies`` extra copies (after ``delay_s``, or at once)
corrupt            frame                        payload bits flipped (``byte``, ``mask``) after the
                                                sender's E2E CRC was computed
freeze_counter     node (heartbeat) or E2E      the alive counter stays at ``value`` (default: the
                   frame                        last one sent); a frame's CRC is recomputed
silence            node                         the node sends nothing (heartbeat loss)
bus_off            node                         its CAN controller is bus-off: sends and receives
                                                nothing, its transmit queue is flushed
reset              node                         brown-out: it reboots now (instantaneous)
stick_encoder      wheel 1..4 or fl/fr/rr/rl    its encoder count stays constant
stall_joint        arm joint 1..6               the joint does not move (arm physics)
=================  ==========================  ===================================================

Frame matching (``drop``, ``delay``, ``duplicate``, ``corrupt``, ``freeze_counter`` on a frame):
the target is a DBC frame name (``JointCommand_3``), a family (``JointCommand``: all six, or
``Heartbeat``: every node's), an arbitration ID (``0x220`` or ``544``) or ``*`` (every frame);
``sender`` restricts it to frames from one node. Frame faults see the frames an endpoint *sends*
(on the way to the bus), so a fault on a host command is seen by every receiver alike. Details:

- ``corrupt`` models an error CAN's own CRC-15 did not catch (or a fault between the E2E layer
  and the controller): the payload changes after the sender's E2E CRC-8, so a protected frame is
  rejected by the receiver's E2E check (CRC_ERROR, counted); an unprotected one (feedback) is
  decoded with the wrong value, as it would be.
- ``delay`` keeps order: a frame sent after the window ends waits behind the frames of its ID
  and sender still held (CAN never reorders one sender's frames of one ID).
- ``freeze_counter`` on a node: the board's heartbeat keeps its counter (its E2E counter does not
  advance meanwhile, so after the end the next counter is the frozen one + 1). On a frame: the
  counter is rewritten and the CRC recomputed, but the sender's own counter goes on, so the
  first frame after the end is a jump (WRONG_SEQUENCE if more than ``max_delta_counter - 1``
  frames were frozen). Receivers' checkers with a timeout take a stale counter as a new
  sequence (INITIAL) once nothing was accepted for the frame's timeout.
- ``silence`` on a plant node uses its ``silenced`` hook (it runs, but sends nothing); on another
  node (the host) every frame it sends is dropped.

How it runs in a runner (``attach``): the injector is a
:class:`~ammr.runtime.lockstep.FrameFilter`. ``process(t_s, sender, frames)``
transforms the frames an endpoint sends; ``release(t_s)`` returns held (delayed) frames that are
due *and* is the injector's time hook: every scheduled start and end at or before ``t_s`` is
applied there; ``next_wakeup_s()`` returns the earliest of the next scheduled start/end and the
next held frame, so the runner wakes exactly then. The lockstep runner calls ``release`` before
it polls the endpoints (and re-reads their wakeups when a filter is due), so a fault that starts
at ``t`` affects everything the endpoints do at ``t`` (the interval is ``[start, end)``); frames
already on the wire finish. A start by frame count is decided inside ``process``, right after
the N-th counted frame passed (it is not affected; the next one is): a frame fault acts from
the next frame on, a node or physics fault is applied by the time hook at that same time.
Logged times are the runner's times at which a start or end was applied.

The realtime runner (python-can) must, with its own clock ``t``:

1. pass every frame a plant node polled through ``frames = inj.process(t, node.name, frames)``
   before ``bus.send``;
2. pass every frame read from the bus through ``inj.process(t, sender, [frame])`` (``sender`` =
   the spec's sender of the ID, ``spec.by_id[id].sender``, or ``""`` if unknown) before handing
   it to the nodes, so host commands can be dropped/delayed/duplicated/corrupted on the way in;
3. on every loop iteration call ``inj.release(t)``: a returned ``(sender, frame)`` whose sender is
   a local node goes to the bus, any other goes to the nodes;
4. wake up no later than ``inj.next_wakeup_s()``;
5. call :meth:`FaultInjector.clear` and :meth:`FaultInjector.add` only on its loop thread.

``process`` applies the transitions that are due itself if it is called at a time ``release``
has not seen yet (frames read from the bus before ``release`` runs). There, ``bus_off`` has no
simulated controller to switch off, so it is emulated: the node's frames are dropped and the
node ignores what it receives; its real controller stays on the bus.

Pure and deterministic: no clock, no I/O; a probabilistic fault draws from its own
``random.Random(seed)`` (default seed 0), so the same run gives the same frames.
"""

from __future__ import annotations

import heapq
import math
import random
import re
import tomllib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

from ammr.errors import ConfigError, InputError
from ammr.firmware_spec.spec import FrameSpec, Spec
from ammr.protocol.crc import e2e_crc
from ammr.protocol.frame import Frame

__all__ = [
    "KINDS", "FRAME_KINDS", "NODE_KINDS", "PHYSICS_KINDS", "Fault", "FaultEvent", "FaultSchedule",
    "FaultInjector", "parse_fault", "parse_faults", "format_fault", "check_fault", "load_scenario",
    "loads_scenario", "dump_scenario", "scenario_names", "SCENARIO_VERSION",
]

FRAME_KINDS = ("drop", "delay", "duplicate", "corrupt")
NODE_KINDS = ("freeze_counter", "silence", "bus_off", "reset")
PHYSICS_KINDS = ("stick_encoder", "stall_joint")
KINDS = FRAME_KINDS + NODE_KINDS + PHYSICS_KINDS

_FRAME_PARAMS = ("sender", "probability", "seed")
#: The parameters each kind takes (every other parameter must be left at None).
PARAMS: dict[str, tuple[str, ...]] = {
    "drop": _FRAME_PARAMS,
    "delay": _FRAME_PARAMS + ("delay_s",),
    "duplicate": _FRAME_PARAMS + ("copies", "delay_s"),
    "corrupt": _FRAME_PARAMS + ("byte", "mask"),
    "freeze_counter": ("sender", "value"),
    "silence": (),
    "bus_off": (),
    "reset": (),
    "stick_encoder": (),
    "stall_joint": (),
}
_PARAM_NAMES = ("sender", "probability", "seed", "delay_s", "copies", "byte", "mask", "value")
# Kinds that may end after a number of affected frames (freeze_counter only on a frame target).
_FRAME_COUNTED = FRAME_KINDS + ("freeze_counter",)

SCENARIO_VERSION = 1
_SCENARIO_DIR = "data/scenarios"


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# ---------------------------------------------------------------------------------------------
# The fault

@dataclass(frozen=True, slots=True)
class Fault:
    """One scheduled fault (see the module docstring for the kinds and targets).

    Start: ``at_s`` (seconds on the runner's clock) or ``after_frames`` (after the N-th frame of
    ``count``: a frame name/family/ID, default the fault's own target frames); neither: at 0.
    End: ``duration_s`` seconds after the start and/or after ``frames`` affected frames (frame
    kinds); neither: permanent, until :meth:`FaultInjector.clear`. ``reset`` is instantaneous.
    Parameters (``None``: the default, listed in ``PARAMS`` per kind): ``sender`` (frames from
    that node only), ``probability`` (0 < p <= 1, default 1) and ``seed`` (default 0) for a random
    subset of the matching frames, ``delay_s``, ``copies`` (default 1), ``byte`` (default: the
    last byte) and ``mask`` (XOR mask of that byte, default 0x01), ``value`` (frozen counter).
    Invalid combinations raise :class:`~ammr.errors.InputError` naming the field; targets are
    checked against a spec by :func:`check_fault` (and by the injector).
    """

    kind: str
    target: str
    at_s: float | None = None
    after_frames: int | None = None
    count: str | None = None
    duration_s: float | None = None
    frames: int | None = None
    sender: str | None = None
    probability: float | None = None
    seed: int | None = None
    delay_s: float | None = None
    copies: int | None = None
    byte: int | None = None
    mask: int | None = None
    value: int | None = None

    def __post_init__(self) -> None:
        kind = self.kind
        if kind not in PARAMS:
            raise InputError(f"unknown fault kind {kind!r} (kinds: {', '.join(KINDS)})", field="kind", value=kind)
        target = self.target
        if _is_int(target):
            object.__setattr__(self, "target", target := str(target))
        if not isinstance(target, str) or not target.strip():
            raise InputError(f"{kind}: target = {target!r} must be a non-empty name", field="target", value=target)
        if target != target.strip():
            object.__setattr__(self, "target", target.strip())
        if self.at_s is not None and self.after_frames is not None:
            raise InputError(f"{kind}:{self.target}: give at_s or after_frames, not both", field="at_s",
                             value=self.at_s)
        if self.at_s is not None:
            if not _is_num(self.at_s) or not math.isfinite(self.at_s) or self.at_s < 0:
                raise InputError(f"{kind}:{self.target}: at_s = {self.at_s!r} must be a time >= 0 s", field="at_s",
                                 value=self.at_s)
            object.__setattr__(self, "at_s", float(self.at_s))
        if self.after_frames is not None and (not _is_int(self.after_frames) or self.after_frames < 1):
            raise InputError(f"{kind}:{self.target}: after_frames = {self.after_frames!r} must be an integer >= 1",
                             field="after_frames", value=self.after_frames)
        if self.count is not None:
            if self.after_frames is None:
                raise InputError(f"{kind}:{self.target}: count = {self.count!r} needs after_frames", field="count",
                                 value=self.count)
            if _is_int(self.count):
                object.__setattr__(self, "count", str(self.count))
            if not isinstance(self.count, str) or not self.count:
                raise InputError(f"{kind}:{self.target}: count = {self.count!r} must be a frame name, family or ID",
                                 field="count", value=self.count)
        if self.duration_s is not None:
            if not _is_num(self.duration_s) or not (self.duration_s > 0 and math.isfinite(self.duration_s)):
                raise InputError(f"{kind}:{self.target}: duration_s = {self.duration_s!r} must be a time > 0 s "
                                 "(leave it out for a permanent fault)", field="duration_s", value=self.duration_s)
            object.__setattr__(self, "duration_s", float(self.duration_s))
        if self.frames is not None:
            if kind not in _FRAME_COUNTED:
                raise InputError(f"{kind}:{self.target}: frames = {self.frames!r}: only frame faults "
                                 f"({', '.join(_FRAME_COUNTED)}) end after a number of frames", field="frames",
                                 value=self.frames)
            if not _is_int(self.frames) or self.frames < 1:
                raise InputError(f"{kind}:{self.target}: frames = {self.frames!r} must be an integer >= 1",
                                 field="frames", value=self.frames)
        if kind == "reset" and (self.duration_s is not None or self.frames is not None):
            raise InputError(f"reset:{self.target}: a reset is instantaneous, it takes no duration",
                             field="duration_s", value=self.duration_s)
        allowed = PARAMS[kind]
        for name in _PARAM_NAMES:
            v = getattr(self, name)
            if v is not None and name not in allowed:
                raise InputError(f"{kind}:{self.target}: {kind} takes no parameter {name!r} "
                                 f"({'takes: ' + ', '.join(allowed) if allowed else 'takes none'})",
                                 field=name, value=v)
        self._check_params()

    def _check_params(self) -> None:
        where = f"{self.kind}:{self.target}"
        if self.sender is not None and (not isinstance(self.sender, str) or not self.sender):
            raise InputError(f"{where}: sender = {self.sender!r} must be a node name", field="sender", value=self.sender)
        p = self.probability
        if p is not None:
            if not _is_num(p) or not 0.0 < p <= 1.0:
                raise InputError(f"{where}: probability = {p!r} must be in (0, 1]", field="probability", value=p)
            object.__setattr__(self, "probability", float(p))
        for name in ("seed", "copies", "byte", "mask", "value"):
            v = getattr(self, name)
            if v is not None and not _is_int(v):
                raise InputError(f"{where}: {name} = {v!r} must be an integer", field=name, value=v)
        if self.seed is not None and self.seed < 0:
            raise InputError(f"{where}: seed = {self.seed!r} must be >= 0", field="seed", value=self.seed)
        if self.copies is not None and not 1 <= self.copies <= 100:
            raise InputError(f"{where}: copies = {self.copies!r} must be 1..100", field="copies", value=self.copies)
        if self.byte is not None and not 0 <= self.byte <= 7:
            raise InputError(f"{where}: byte = {self.byte!r} must be 0..7", field="byte", value=self.byte)
        if self.mask is not None and not 1 <= self.mask <= 0xFF:
            raise InputError(f"{where}: mask = {self.mask!r} must be 0x01..0xFF", field="mask", value=self.mask)
        if self.value is not None and self.value < 0:
            raise InputError(f"{where}: value = {self.value!r} must be >= 0", field="value", value=self.value)
        d = self.delay_s
        if d is not None:
            if not _is_num(d) or not math.isfinite(d) or d < 0 or (self.kind == "delay" and d == 0):
                raise InputError(f"{where}: delay_s = {d!r} must be a time {'> 0' if self.kind == 'delay' else '>= 0'} s",
                                 field="delay_s", value=d)
            object.__setattr__(self, "delay_s", float(d))
        if self.kind == "delay" and d is None:
            raise InputError(f"{where}: delay needs delay_s", field="delay_s", value=None)

    @property
    def start_s(self) -> float | None:
        """The scheduled start time, None if the start is by frame count."""
        if self.after_frames is not None:
            return None
        return 0.0 if self.at_s is None else self.at_s

    @property
    def params(self) -> dict[str, Any]:
        """The parameters that are set (not None)."""
        return {n: getattr(self, n) for n in _PARAM_NAMES if getattr(self, n) is not None}

    def __str__(self) -> str:
        return format_fault(self)


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """A fault started or ended: ``phase`` is ``"start"`` or ``"end"``; ``t_s`` the runner's time;
    ``index`` the fault's position in the injector (several faults may look alike)."""

    t_s: float
    kind: str
    target: str
    phase: str
    detail: str = ""
    index: int = 0


@dataclass(frozen=True, slots=True)
class FaultSchedule:
    """An ordered list of faults, as a scenario file or the ``--fault`` options give it."""

    faults: tuple[Fault, ...] = ()
    name: str = ""
    description: str = ""
    source: str = ""

    def __iter__(self) -> Iterator[Fault]:
        return iter(self.faults)

    def __len__(self) -> int:
        return len(self.faults)

    def __add__(self, other: "FaultSchedule | Iterable[Fault]") -> "FaultSchedule":
        return FaultSchedule(self.faults + tuple(other), self.name, self.description, self.source)


# ---------------------------------------------------------------------------------------------
# Targets against the spec

_ANY = "*"


def _frames_of(spec: Spec, target: str, what: str = "target") -> tuple[int, ...] | None:
    """Arbitration IDs a frame target names (None: every frame)."""
    if target == _ANY:
        return None
    if target in spec.frames:
        return (spec.frames[target].frame_id,)
    if target in spec.families:
        return tuple(f.frame_id for f in spec.families[target])
    low = target.lower()
    for name, f in spec.frames.items():
        if name.lower() == low:
            return (f.frame_id,)
    for name, fam in spec.families.items():
        if name.lower() == low:
            return tuple(f.frame_id for f in fam)
    try:
        fid = int(target, 0)
    except ValueError:
        fid = None
    if fid is not None:
        if not 0 <= fid <= 0x7FF:
            raise InputError(f"{what} {target!r}: a standard CAN ID is 0..0x7FF", field=what, value=target)
        return (fid,)
    fams = [n for n, fam in spec.families.items() if len(fam) > 1]
    raise InputError(f"unknown frame {what} {target!r}: not a frame name, family or ID of the spec "
                     f"(frames: {', '.join(spec.frames)}; families: {', '.join(fams)}; or an ID like 0x220, or *)",
                     field=what, value=target)


def _node_of(spec: Spec, target: str, what: str = "target") -> str:
    if target in spec.nodes:
        return target
    for name, n in spec.nodes.items():
        if target.lower() in (name.lower(), n.dbc_name.lower()):
            return name
    raise InputError(f"unknown node {what} {target!r} (nodes: {', '.join(spec.nodes)})", field=what, value=target)


def _wheel_names(spec: Spec) -> tuple[str, ...]:
    # The plant's wheel slots (robot.toml wheel_order) by the names the signals use: fl, fr, rr, rl.
    from ammr.firmware_spec.robot import WHEEL_TOKENS

    return tuple(WHEEL_TOKENS[w] for w in spec.robot.base.wheel_order)


def _wheel_of(spec: Spec, target: str) -> int:
    names = _wheel_names(spec)
    t = target.lower()
    if t in names:
        return names.index(t)
    if t.isdigit() and 1 <= int(t) <= len(names):
        return int(t) - 1
    raise InputError(f"unknown wheel {target!r} (wheels 1..{len(names)} or {', '.join(names)})", field="target",
                     value=target)


def _joint_of(spec: Spec, target: str, n: int | None = None) -> int:
    n = n if n is not None else len(spec.joint_limits.velocity_max_rad_s)
    t = target.lower().removeprefix("joint").removeprefix("j")
    if t.isdigit() and 1 <= int(t) <= n:
        return int(t) - 1
    raise InputError(f"unknown joint {target!r} (joints 1..{n})", field="target", value=target)


def _is_frame_target(spec: Spec, fault: Fault) -> bool:
    """freeze_counter names a node (its heartbeat) or an E2E frame."""
    if fault.kind in FRAME_KINDS:
        return True
    if fault.kind == "freeze_counter":
        try:
            _node_of(spec, fault.target)
            return False
        except InputError:
            return True
    return False


def check_fault(fault: Fault, spec: Spec | None = None) -> Fault:
    """Check ``fault``'s targets (and frame-dependent parameters) against ``spec`` (default: the
    shipped one); returns the fault or raises :class:`~ammr.errors.InputError` naming what is wrong."""
    spec = spec if spec is not None else _default_spec()
    k = fault.kind
    if fault.sender is not None:
        _node_of(spec, fault.sender, "sender")
    if fault.count is not None:
        _frames_of(spec, fault.count, "count")
    if k in ("stick_encoder",):
        _wheel_of(spec, fault.target)
    elif k == "stall_joint":
        _joint_of(spec, fault.target)
    elif _is_frame_target(spec, fault):
        ids = _frames_of(spec, fault.target)
        if k == "freeze_counter":
            for fid in ids if ids is not None else spec.by_id:
                fs = spec.by_id.get(fid)
                if fs is None or not fs.has_e2e:
                    raise InputError(f"freeze_counter:{fault.target}: 0x{fid:03X} "
                                     f"({fs.name if fs else 'not in the spec'}) has no E2E alive counter",
                                     field="target", value=fault.target)
            if fault.value is not None and fault.value >= spec.e2e.counter_modulus:
                raise InputError(f"freeze_counter:{fault.target}: value = {fault.value} must be "
                                 f"0..{spec.e2e.counter_modulus - 1}", field="value", value=fault.value)
    else:
        node = _node_of(spec, fault.target)
        if k == "freeze_counter" and fault.value is not None and fault.value >= spec.e2e.counter_modulus:
            raise InputError(f"freeze_counter:{node}: value = {fault.value} must be 0..{spec.e2e.counter_modulus - 1}",
                             field="value", value=fault.value)
    if fault.after_frames is not None and fault.count is None and not _is_frame_target(spec, fault):
        raise InputError(f"{k}:{fault.target}: a start by frame count needs the frame to count "
                         f"(e.g. @WheelCommand#{fault.after_frames}, or count = \"WheelCommand\")",
                         field="count", value=None)
    return fault


def _default_spec() -> Spec:
    from ammr.firmware_spec import default_spec

    return default_spec()


# ---------------------------------------------------------------------------------------------
# The injector

_PENDING, _ACTIVE, _DONE = 0, 1, 2


class _Armed:
    """Run-time state of one fault in an injector."""

    __slots__ = ("fault", "index", "state", "t_start", "t_end", "ids", "count_ids", "seen", "affected", "rng",
                 "node", "local", "slot", "frame_fn", "value", "last_counter", "frozen", "emulated", "sender", "why")

    def __init__(self, fault: Fault, index: int) -> None:
        self.fault = fault
        self.index = index
        self.state = _PENDING
        self.t_start: float | None = fault.start_s
        self.t_end: float | None = None
        self.ids: frozenset[int] | None = None       # frame faults: matching IDs (None: all)
        self.count_ids: frozenset[int] | None = None  # start by frame count: counted IDs (None: all)
        self.seen = 0
        self.affected = 0
        self.rng = random.Random(fault.seed or 0)
        self.node: str | None = None                  # node faults: spec node name
        self.local: Any = None                        # the plant's FirmwareNode, if the node is in the plant
        self.slot = -1                                # wheel / joint index (0-based)
        self.frame_fn: Callable[[float, str, Frame], list[Frame]] | None = None
        self.value: int | None = fault.value
        self.last_counter: dict[int, int] = {}        # freeze_counter: last counter seen per ID
        self.frozen: dict[int, int] = {}              # freeze_counter: the value per ID while active
        self.emulated = False
        self.sender: str | None = fault.sender        # frames from this endpoint only (None: any)
        self.why = ""                                 # why it starts (a frame count reached)

    def matches(self, sender: str, frame: Frame) -> bool:
        ids = self.ids
        if ids is not None and frame.arbitration_id not in ids:
            return False
        s = self.sender
        return s is None or s == sender

    def hit(self) -> bool:
        p = self.fault.probability
        return p is None or p >= 1.0 or self.rng.random() < p


class FaultInjector:
    """Applies ``faults`` to ``plant`` (a :class:`~ammr.plant_models.plant.RobotPlant`, or None for
    frame faults only) inside a runner. See the module docstring for the runner contract.

    ``events``: the :class:`FaultEvent` log; ``listeners``: callables that get each event as it is
    logged (a live status line, a recorder). Targets are checked at construction (and in
    :meth:`add`): an unknown frame, node, wheel or joint, or a plant without what the fault needs,
    raises :class:`~ammr.errors.InputError`.
    """

    def __init__(self, plant: Any = None, faults: Iterable[Fault] = (), *, spec: Spec | None = None) -> None:
        self.plant = plant
        self.spec: Spec = spec if spec is not None else (plant.spec if plant is not None else _default_spec())
        self.events: list[FaultEvent] = []
        self.listeners: list[Callable[[FaultEvent], None]] = []
        self._armed: list[_Armed] = []
        self._nodes: dict[str, Any] = {n.name: n for n in getattr(plant, "nodes", ())} if plant is not None else {}
        self._sim_buses: dict[str, Any] = {}
        self._runner: Any = None
        self._t = -math.inf
        self._t_release = -math.inf
        self._held: list[tuple[float, int, str, Frame]] = []
        self._order: dict[tuple[str, int], float] = {}  # (sender, ID) -> last release of a delayed frame
        self._seq = 0
        self._refs: dict[tuple[str, Any], int] = {}
        self._hot: list[_Armed] = []        # active faults with a frame function
        self._counting: list[_Armed] = []   # pending faults that start by frame count
        self._watching: list[_Armed] = []   # freeze_counter faults that need the last counter seen
        self._busy = False
        for f in faults:
            self.add(f)

    # -- set-up ---------------------------------------------------------------------------------
    def attach(self, runner: Any) -> "FaultInjector":
        """Put the injector in ``runner.filters``; use its simulated buses (``SimBus``) for bus-off."""
        if self not in runner.filters:
            runner.filters.append(self)
        self._runner = runner
        self._sim_buses = {name: bus for name, bus in getattr(runner, "buses", {}).items()
                           if hasattr(bus, "set_bus_off")}
        return self

    def add(self, fault: Fault) -> Fault:
        """Arm one more fault (also while running: a start time in the past starts it now, for its
        whole duration)."""
        if not isinstance(fault, Fault):
            raise InputError(f"not a Fault: {fault!r}", field="fault", value=fault)
        check_fault(fault, self.spec)
        a = _Armed(fault, len(self._armed))
        now = self._runner.t_s if self._runner is not None else self._t
        if a.t_start is not None and a.t_start < now:
            a.t_start = now  # armed late: it starts now, for its whole duration
        self._resolve(a)
        self._armed.append(a)
        self._reindex()
        return fault

    def _resolve(self, a: _Armed) -> None:
        f, spec = a.fault, self.spec
        if f.after_frames is not None:
            counted = f.count if f.count is not None else f.target
            ids = _frames_of(spec, counted, "count")
            a.count_ids = None if ids is None else frozenset(ids)
        k = f.kind
        if _is_frame_target(spec, f):
            ids = _frames_of(spec, f.target)
            a.ids = None if ids is None else frozenset(ids)
            a.frame_fn = self._frame_function(a)
            return
        if k == "stick_encoder":
            self._need_plant(f, "world")
            a.slot = _wheel_of(spec, f.target)
            return
        if k == "stall_joint":
            self._need_plant(f, "arm")
            flags = _stall_flags(self.plant)
            if flags is None:
                raise InputError(f"stall_joint:{f.target}: this plant's arm has no per-joint stall flags "
                                 "(looked for plant.arm.joints.stalled); the arm model does not support stalling",
                                 field="target", value=f.target)
            a.slot = _joint_of(spec, f.target, len(flags))
            return
        a.node = node = _node_of(spec, f.target)
        a.local = self._nodes.get(node)
        if a.local is None:
            if k == "reset":
                raise InputError(f"reset:{node}: only a node of the plant can be reset "
                                 f"(plant nodes: {', '.join(self._nodes) or 'none'})", field="target", value=f.target)
            if k == "silence":
                # A node outside the plant (the host): drop everything it sends.
                a.ids, a.frame_fn, a.sender = None, _drop_all, node
            elif k == "freeze_counter":
                hb = spec.frame(spec.nodes[node].heartbeat)
                a.ids = frozenset((hb.frame_id,))
                a.frame_fn = self._frame_function(a)
        elif k == "freeze_counter":
            a.ids = frozenset((spec.frame(spec.nodes[node].heartbeat).frame_id,))  # watched, not rewritten

    def _need_plant(self, f: Fault, what: str) -> None:
        if self.plant is None or not hasattr(self.plant, what):
            raise InputError(f"{f.kind}:{f.target}: needs a plant with {what!r} (FaultInjector(plant, ...))",
                             field="target", value=f.target)

    # -- queries --------------------------------------------------------------------------------
    @property
    def faults(self) -> list[Fault]:
        return [a.fault for a in self._armed]

    def active(self) -> list[Fault]:
        """The faults in effect now."""
        return [a.fault for a in self._armed if a.state == _ACTIVE]

    def affected(self, which: Fault | int) -> int:
        """How many frames a frame fault has acted on so far."""
        return sum(a.affected for a in self._select(which))

    def window(self, which: Fault | int) -> tuple[float | None, float | None]:
        """``(start, end)`` times of a fault from the log (None: not started / not ended)."""
        idx = {a.index for a in self._select(which)}
        start = next((e.t_s for e in self.events if e.index in idx and e.phase == "start"), None)
        end = next((e.t_s for e in self.events if e.index in idx and e.phase == "end"), None)
        return start, end

    def _select(self, which: Fault | int | None) -> list[_Armed]:
        if which is None:
            return list(self._armed)
        if _is_int(which):
            return [self._armed[which]]
        return [a for a in self._armed if a.fault == which]

    # -- FrameFilter ----------------------------------------------------------------------------
    def next_wakeup_s(self) -> float:
        t = self._held[0][0] if self._held else math.inf
        for a in self._armed:
            if a.state == _PENDING:
                if a.t_start is not None and a.t_start < t:
                    t = a.t_start
            elif a.state == _ACTIVE and a.t_end is not None and a.t_end < t:
                t = a.t_end
        return t

    def release(self, t_s: float) -> list[tuple[str, Frame]]:
        if t_s > self._t_release:
            self._t_release = t_s
        self._update(t_s)
        held = self._held
        if self._order and (not held or held[0][0] > t_s):
            # Forget the order constraints that have expired (nothing of theirs is held any more).
            self._order = {k: due for k, due in self._order.items() if due > t_s}
        if not held or held[0][0] > t_s:
            return []
        out = []
        while held and held[0][0] <= t_s:
            _, _, sender, frame = heapq.heappop(held)
            out.append((sender, frame))
        return out

    def process(self, t_s: float, sender: str, frames: list[Frame]) -> list[Frame]:
        if t_s > self._t_release:
            # A runner that calls process before release at this time (realtime: frames read from
            # the bus): apply what is due first. The lockstep runner always releases first.
            self._update(t_s)
        if not (self._hot or self._counting or self._watching or self._order):
            return frames
        out: list[Frame] = []
        for fr in frames:
            for a in self._watching:
                if a.matches(sender, fr):
                    self._note_counter(a, fr)
            items = [fr]
            for a in list(self._hot):
                if a.state != _ACTIVE or not a.matches(sender, fr) or not items:
                    continue
                if not a.hit():
                    continue
                new: list[Frame] = []
                for it in items:
                    new += a.frame_fn(t_s, sender, it)
                items = new
                a.affected += 1
                if a.fault.frames is not None and a.affected >= a.fault.frames:
                    self._end(a, t_s, "after " + _plural(a.affected, "frame"))
            if self._order and items:
                items = self._keep_order(t_s, sender, items)
            out += items
            if self._counting:
                for a in list(self._counting):
                    ids = a.count_ids
                    if ids is None or fr.arbitration_id in ids:
                        a.seen += 1
                        if a.seen >= a.fault.after_frames:
                            a.t_start = t_s
                            a.why = f"{_plural(a.seen, 'frame')} of {a.fault.count or a.fault.target} seen"
                            if a.frame_fn is not None:
                                self._start(a, t_s, a.why)  # from the next frame on
                            else:
                                # A node or physics fault starts in release() at this same time:
                                # next_wakeup_s() is now t_s, so the runner comes back for it and
                                # re-reads the endpoints' timers.
                                self._reindex()
        return out

    # -- clearing -------------------------------------------------------------------------------
    def clear(self, which: Fault | int | None = None, *, t_s: float | None = None) -> None:
        """End the active faults (all, or those equal to ``which`` / at that index) now, and cancel
        them if they have not started. ``t_s`` defaults to the runner's (or the last seen) time."""
        if t_s is None:
            t_s = self._runner.t_s if self._runner is not None else self._t
        for a in self._select(which):
            if a.state == _ACTIVE:
                self._end(a, t_s, "cleared")
            elif a.state == _PENDING:
                a.state = _DONE
        self._reindex()

    # -- the schedule -----------------------------------------------------------------------------
    def _update(self, t_s: float) -> None:
        if t_s > self._t:
            self._t = t_s
        if self._busy:
            return
        self._busy = True
        try:
            while True:
                best, best_t, best_is_end = None, math.inf, False
                for a in self._armed:
                    if a.state == _ACTIVE and a.t_end is not None:
                        tt, is_end = a.t_end, True
                    elif a.state == _PENDING and a.t_start is not None:
                        tt, is_end = a.t_start, False
                    else:
                        continue
                    # In time order; at equal times ends before starts, then by index.
                    if tt < best_t or (tt == best_t and is_end and not best_is_end):
                        best, best_t, best_is_end = a, tt, is_end
                if best is None or best_t > t_s:
                    return
                if best_is_end:
                    self._end(best, t_s, "after %g s" % best.fault.duration_s)
                else:
                    self._start(best, t_s, best.why)
        finally:
            self._busy = False

    def _start(self, a: _Armed, t_s: float, why: str) -> None:
        f = a.fault
        a.state = _ACTIVE
        # The window is [scheduled start, + duration): a runner that comes late (realtime) does
        # not stretch it; a start by frame count is scheduled at that frame.
        scheduled = a.t_start if a.t_start is not None else t_s
        a.t_start = t_s
        if f.duration_s is not None:
            a.t_end = scheduled + f.duration_s
        detail = self._apply(a, t_s)
        self._log(t_s, a, "start", "; ".join(x for x in (detail, why) if x))
        if f.kind == "reset":
            self._end(a, t_s, "instantaneous")
        self._reindex()

    def _end(self, a: _Armed, t_s: float, why: str) -> None:
        if a.state != _ACTIVE:
            return
        a.state = _DONE
        detail = self._unapply(a, t_s)
        if a.frame_fn is not None and not (a.fault.frames is not None and a.affected >= a.fault.frames):
            detail = "; ".join(x for x in (detail, f"{_plural(a.affected, 'frame')} affected") if x)
        self._log(t_s, a, "end", "; ".join(x for x in (why, detail) if x))
        self._reindex()

    def _reindex(self) -> None:
        self._hot = [a for a in self._armed if a.state == _ACTIVE and a.frame_fn is not None]
        self._counting = [a for a in self._armed
                          if a.state == _PENDING and a.fault.after_frames is not None and a.t_start is None]
        self._watching = [a for a in self._armed if a.fault.kind == "freeze_counter" and a.state == _PENDING
                          and a.ids is not None and a.value is None]

    def _log(self, t_s: float, a: _Armed, phase: str, detail: str) -> None:
        ev = FaultEvent(t_s, a.fault.kind, a.fault.target, phase, detail, a.index)
        self.events.append(ev)
        for fn in self.listeners:
            fn(ev)

    # -- applying node and physics faults ----------------------------------------------------------
    def _flag(self, key: tuple[str, Any], on: bool) -> bool:
        """Reference-count an on/off effect (overlapping faults of one kind); True if it is on."""
        n = self._refs.get(key, 0) + (1 if on else -1)
        self._refs[key] = max(n, 0)
        return n > 0

    def _apply(self, a: _Armed, t_s: float) -> str:
        k = a.fault.kind
        if k == "stick_encoder":
            wheels = self.plant.world.wheels
            wheels.stuck[a.slot] = self._flag(("stuck", a.slot), True)
            return f"wheel {_wheel_names(self.spec)[a.slot]} encoder stuck"
        if k == "stall_joint":
            flags = _stall_flags(self.plant)
            flags[a.slot] = self._flag(("stall", a.slot), True)
            return f"joint {a.slot + 1} stalled"
        if a.frame_fn is not None:
            if k == "freeze_counter":
                a.frozen = {fid: (a.value if a.value is not None else a.last_counter.get(fid, 0)) for fid in a.ids}
            return self._frame_detail(a)
        node, local = a.node, a.local
        if k == "silence":
            local.silenced = self._flag(("silence", node), True)
            return f"node {node} silent"
        if k == "freeze_counter":
            if a.value is None:
                a.value = next(iter(a.last_counter.values()), 0)  # the last counter it sent
            local.frozen_counter = a.value
            return f"node {node} heartbeat counter frozen at {a.value}"
        if k == "reset":
            local.reset(t_s)
            return f"node {node} rebooted"
        if k == "bus_off":
            until = a.t_end if a.t_end is not None else math.inf
            buses = [b for b in self._sim_buses.values() if node in b.ports]
            if buses:
                for b in buses:
                    b.set_bus_off(node, until)
                return f"node {node} bus-off on {', '.join(b.name for b in buses)}"
            # No simulated controller (realtime runner): drop what it sends, ignore what it receives.
            a.emulated = True
            a.ids, a.frame_fn, a.sender = None, _drop_all, node
            if local is not None and self._flag(("deaf", node), True):
                local.on_frame = _deaf
            return f"node {node} bus-off (emulated: frames dropped, reception ignored)"
        raise AssertionError(k)  # pragma: no cover

    def _unapply(self, a: _Armed, t_s: float) -> str:
        k, node, local = a.fault.kind, a.node, a.local
        if k == "stick_encoder":
            self.plant.world.wheels.stuck[a.slot] = self._flag(("stuck", a.slot), False)
        elif k == "stall_joint":
            _stall_flags(self.plant)[a.slot] = self._flag(("stall", a.slot), False)
        elif k == "silence" and local is not None:
            local.silenced = self._flag(("silence", node), False)
        elif k == "freeze_counter" and a.frame_fn is None:
            others = [b for b in self._armed if b is not a and b.state == _ACTIVE and b.fault.kind == "freeze_counter"
                      and b.node == node and b.frame_fn is None]
            local.frozen_counter = others[-1].value if others else None
        elif k == "bus_off":
            if a.emulated:
                if local is not None and not self._flag(("deaf", node), False):
                    local.__dict__.pop("on_frame", None)
                a.frame_fn = None
            else:
                for b in self._sim_buses.values():
                    if node in b.ports and b.is_bus_off(node, t_s):
                        b.set_bus_off(node, t_s)  # cleared early: back on the bus now
        return ""

    def _frame_detail(self, a: _Armed) -> str:
        f = a.fault
        spec = self.spec
        if a.ids is None:
            what = "every frame"
        else:
            names = [spec.by_id[i].name if i in spec.by_id else f"0x{i:03X}" for i in sorted(a.ids)]
            what = ", ".join(names) if len(names) <= 3 else f"{len(names)} frames"
        src = f" from {a.sender}" if a.sender else ""
        extra = ""
        if f.kind == "freeze_counter":
            vals = sorted(set(a.frozen.values()))
            extra = f", counter frozen at {', '.join(map(str, vals))}"
        elif f.kind == "delay":
            extra = f", by {f.delay_s:g} s"
        elif f.kind == "corrupt":
            extra = f", {'last byte' if f.byte is None else f'byte {f.byte}'} ^= 0x{f.mask or 1:02X}"
        elif f.kind == "duplicate":
            extra = f", {f.copies or 1} extra cop{'y' if (f.copies or 1) == 1 else 'ies'}"
        if f.probability is not None and f.probability < 1:
            extra += f", p = {f.probability:g} (seed {f.seed or 0})"
        return f"{what}{src}{extra}"

    # -- frame functions ----------------------------------------------------------------------------
    def _frame_function(self, a: _Armed) -> Callable[[float, str, Frame], list[Frame]]:
        f = a.fault
        k = f.kind
        if k == "drop":
            return _drop_all
        if k == "delay":
            d = f.delay_s

            def delay(t_s: float, sender: str, fr: Frame) -> list[Frame]:
                due = t_s + d
                key = (sender, fr.arbitration_id)
                if self._order.get(key, -math.inf) < due:
                    self._order[key] = due
                self._hold(due, sender, fr)
                return []

            return delay
        if k == "duplicate":
            n, d = f.copies or 1, f.delay_s or 0.0

            def duplicate(t_s: float, sender: str, fr: Frame) -> list[Frame]:
                if d > 0:
                    for _ in range(n):
                        self._hold(t_s + d, sender, fr)
                    return [fr]
                return [fr] * (n + 1)

            return duplicate
        if k == "corrupt":
            mask = f.mask if f.mask is not None else 0x01

            def corrupt(t_s: float, sender: str, fr: Frame) -> list[Frame]:
                data = bytearray(fr.data)
                if not data:
                    return [fr]
                i = f.byte if f.byte is not None and f.byte < len(data) else len(data) - 1
                data[i] ^= mask
                return [fr._replace(data=bytes(data))]

            return corrupt
        if k == "freeze_counter":
            spec = self.spec
            layout = {}
            for fid in (a.ids if a.ids is not None else spec.by_id):
                fs = spec.by_id[fid]
                layout[fid] = _counter_layout(spec, fs)

            def freeze(t_s: float, sender: str, fr: Frame) -> list[Frame]:
                lay = layout.get(fr.arbitration_id)
                if lay is None or len(fr.data) != 8:
                    return [fr]
                return [fr._replace(data=_with_counter(fr.data, a.frozen.get(fr.arbitration_id, 0), *lay))]

            return freeze
        raise AssertionError(k)  # pragma: no cover

    def _keep_order(self, t_s: float, sender: str, items: list[Frame]) -> list[Frame]:
        """A frame must not overtake delayed frames of its ID from its sender (CAN keeps one
        sender's frames of one ID in order): it waits behind them."""
        out = []
        for fr in items:
            key = (sender, fr.arbitration_id)
            due = self._order.get(key)
            if due is None:
                out.append(fr)
            elif due <= t_s:
                del self._order[key]
                out.append(fr)
            else:
                self._hold(due, sender, fr)
        return out

    def _hold(self, due: float, sender: str, fr: Frame) -> None:
        self._seq += 1
        heapq.heappush(self._held, (due, self._seq, sender, fr))

    def _note_counter(self, a: _Armed, fr: Frame) -> None:
        fs = self.spec.by_id.get(fr.arbitration_id)
        if fs is None or not fs.has_e2e:
            return
        c = fs.signal("counter")
        raw = int.from_bytes(fr.data, "little")
        a.last_counter[fr.arbitration_id] = (raw >> c.start) & ((1 << c.length) - 1)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _drop_all(t_s: float, sender: str, fr: Frame) -> list[Frame]:
    return []


def _deaf(frame: Frame) -> None:
    """``on_frame`` of a node whose (emulated) controller is bus-off."""


def _counter_layout(spec: Spec, fs: FrameSpec) -> tuple[int, int, int, int]:
    c, crc = fs.signal("counter"), fs.signal("crc")
    if crc.start % 8 or crc.length != 8 or crc.start // 8 != spec.e2e.crc_byte or spec.e2e.crc_byte != 0:
        raise InputError(f"freeze_counter:{fs.name}: only a CRC in byte 0 is supported", field="target",
                         value=fs.name)
    return c.start, c.length, fs.e2e_data_id, 0


def _with_counter(data: bytes, value: int, start: int, length: int, data_id: int, crc_byte: int) -> bytes:
    raw = int.from_bytes(data, "little")
    mask = ((1 << length) - 1) << start
    raw = (raw & ~mask) | ((value << start) & mask)
    out = bytearray(raw.to_bytes(len(data), "little"))
    # The sender's E2E layer computes the CRC over the frozen counter: the frame is valid but stale.
    out[crc_byte] = e2e_crc(data_id, out)
    return bytes(out)


def _stall_flags(plant: Any) -> list[bool] | None:
    """The arm's per-joint ``stalled`` flags (the joints component of plant.arm), if it has them."""
    arm = getattr(plant, "arm", None)
    if arm is None:
        return None
    for holder in (getattr(arm, "joints", None), getattr(arm, "servos", None), arm):
        flags = getattr(holder, "stalled", None) if holder is not None else None
        if isinstance(flags, list):
            return flags
    return None


# ---------------------------------------------------------------------------------------------
# The compact syntax: KIND:TARGET[@START][+DURATION][,key=value...]

_SYNTAX = "KIND:TARGET[@START][+DURATION][,key=value...]"
_SECONDS = re.compile(r"^(\d+(?:\.\d*)?|\.\d+)(?:[eE]-?\d+)?(ms|s)?$")
_BODY = re.compile(r"^(?P<target>[^@+]+?)\s*(?:@\s*(?P<start>[^+]+?))?\s*(?:\+\s*(?P<dur>.+?))?\s*$")


def _seconds(text: str, what: str, whole: str) -> float:
    t = text.strip()
    m = _SECONDS.match(t)
    if not m:
        raise InputError(f"fault {whole!r}: {what} {text!r} is not a time (seconds like 1.5, 1.5s or 250ms)",
                         field=what, value=text)
    unit = m.group(2)
    x = float(t[: len(t) - len(unit)] if unit else t)
    return x / 1000.0 if unit == "ms" else x


def _int(text: str, what: str, whole: str) -> int:
    try:
        return int(text.strip(), 0)
    except ValueError:
        raise InputError(f"fault {whole!r}: {what} = {text!r} is not an integer", field=what, value=text) from None


def _float(text: str, what: str, whole: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise InputError(f"fault {whole!r}: {what} = {text!r} is not a number", field=what, value=text) from None
    return x


_PARAM_PARSERS: dict[str, Callable[[str, str, str], Any]] = {
    "sender": lambda v, w, s: v.strip(),
    "probability": _float,
    "seed": _int,
    "delay_s": _seconds,
    "copies": _int,
    "byte": _int,
    "mask": _int,
    "value": _int,
}
_PARAM_ALIASES = {"p": "probability", "delay": "delay_s", "from": "sender"}


def parse_fault(text: str, spec: Spec | None = None) -> Fault:
    """A fault from the compact CLI syntax ``KIND:TARGET[@START][+DURATION][,key=value...]``.

    START: seconds (``1.5``, ``1.5s``, ``250ms``) or a frame count ``[FRAME]#N`` (after the N-th
    frame of FRAME, default the target's frames). DURATION: seconds or ``#N`` (N affected frames);
    omitted: until cleared. Keys: ``sender`` (alias ``from``), ``probability`` (``p``), ``seed``,
    ``delay_s`` (``delay``, a time), ``copies``, ``byte``, ``mask``, ``value``. Examples::

        drop:WheelCommand@1.0+0.2          delay:WheelCommand@1+0.5,delay=30ms
        corrupt:WheelCommand@#100+#1       freeze_counter:wheel@2.0+0.5
        reset:wheel@WheelCommand#150       drop:Heartbeat,sender=arm,p=0.5,seed=3

    Targets are checked against ``spec`` (default: the shipped spec). Errors are
    :class:`~ammr.errors.InputError` naming the part of the text that is wrong.
    """
    if not isinstance(text, str):
        raise InputError(f"fault {text!r}: must be a string {_SYNTAX}", field="fault", value=text)
    whole = text.strip()
    kind, sep, rest = whole.partition(":")
    kind = kind.strip()
    if not sep or not kind:
        raise InputError(f"fault {whole!r}: expected {_SYNTAX} (kinds: {', '.join(KINDS)})", field="fault",
                         value=text)
    if kind not in PARAMS:
        raise InputError(f"fault {whole!r}: unknown kind {kind!r} (kinds: {', '.join(KINDS)})", field="kind",
                         value=kind)
    body, *pairs = rest.split(",")
    m = _BODY.match(body)
    if not m:
        raise InputError(f"fault {whole!r}: expected {_SYNTAX}", field="fault", value=text)
    kw: dict[str, Any] = {}
    start, dur = m.group("start"), m.group("dur")
    if start is not None:
        frame, hash_, n = start.partition("#")
        if hash_:
            kw["after_frames"] = _int(n, "after_frames", whole)
            if frame.strip():
                kw["count"] = frame.strip()
        else:
            kw["at_s"] = _seconds(start, "start", whole)
    if dur is not None:
        if dur.startswith("#"):
            kw["frames"] = _int(dur[1:], "frames", whole)
        else:
            kw["duration_s"] = _seconds(dur, "duration", whole)
    for pair in pairs:
        key, eq, value = pair.partition("=")
        key = key.strip()
        key = _PARAM_ALIASES.get(key, key)
        if not eq or key not in _PARAM_PARSERS:
            raise InputError(f"fault {whole!r}: {pair.strip()!r} is not key=value with a known key "
                             f"(keys of {kind}: {', '.join(PARAMS[kind]) or 'none'})", field=key or "fault",
                             value=pair)
        if key in kw:
            raise InputError(f"fault {whole!r}: {key} given twice", field=key, value=value)
        kw[key] = _PARAM_PARSERS[key](value, key, whole)
    try:
        fault = Fault(kind, m.group("target").strip(), **kw)
        return check_fault(fault, spec)
    except InputError as exc:
        raise InputError(f"fault {whole!r}: {exc}", field=exc.field, value=exc.value) from None


def parse_faults(texts: Iterable[str], spec: Spec | None = None) -> FaultSchedule:
    """The faults of repeated ``--fault`` options, in order."""
    return FaultSchedule(tuple(parse_fault(t, spec) for t in texts), source="--fault")


def _fmt_s(x: float) -> str:
    return repr(float(x))


def format_fault(f: Fault) -> str:
    """The compact syntax of ``f`` (``parse_fault(format_fault(f)) == f``)."""
    s = f"{f.kind}:{f.target}"
    if f.after_frames is not None:
        s += f"@{f.count or ''}#{f.after_frames}"
    elif f.at_s is not None:
        s += f"@{_fmt_s(f.at_s)}"
    if f.frames is not None and f.duration_s is None:
        s += f"+#{f.frames}"
    elif f.duration_s is not None:
        s += f"+{_fmt_s(f.duration_s)}"
        if f.frames is not None:
            raise InputError(f"{f.kind}:{f.target}: both duration_s and frames cannot be written in the compact "
                             "syntax (use a scenario file)", field="frames", value=f.frames)
    for name, v in f.params.items():
        s += f",{name}={_fmt_s(v) if isinstance(v, float) else (f'0x{v:02X}' if name == 'mask' else v)}"
    return s


# ---------------------------------------------------------------------------------------------
# Scenario files (TOML)

_FAULT_KEYS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "kind": ("a string", lambda v: isinstance(v, str)),
    "target": ("a string or an integer", lambda v: isinstance(v, str) or _is_int(v)),
    "at_s": ("a number of seconds", _is_num),
    "after_frames": ("an integer", _is_int),
    "count": ("a frame name, family or ID", lambda v: isinstance(v, str) or _is_int(v)),
    "duration_s": ("a number of seconds", _is_num),
    "frames": ("an integer", _is_int),
    "sender": ("a node name", lambda v: isinstance(v, str)),
    "probability": ("a number", _is_num),
    "seed": ("an integer", _is_int),
    "delay_s": ("a number of seconds", _is_num),
    "copies": ("an integer", _is_int),
    "byte": ("an integer", _is_int),
    "mask": ("an integer", _is_int),
    "value": ("an integer", _is_int),
}
_TOP_KEYS = ("version", "name", "description", "fault")


def scenario_names() -> list[str]:
    """The scenarios shipped in ``plant_models/data/scenarios`` (names without ``.toml``)."""
    d = resources.files("ammr.plant_models").joinpath(_SCENARIO_DIR)
    try:
        return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))
    except (FileNotFoundError, NotADirectoryError):  # pragma: no cover - broken install
        return []


def load_scenario(path: str | Path, spec: Spec | None = None) -> FaultSchedule:
    """A scenario file, or a shipped scenario by name (``"watchdog"``, see :func:`scenario_names`).

    Errors are :class:`~ammr.errors.ConfigError` naming the file, the key (``fault[2].delay_s``)
    and the value.
    """
    p = Path(path)
    if p.is_file():
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read scenario {p}: {exc.strerror or exc}", field="path", value=str(p)) from None
        return loads_scenario(text, str(p), spec)
    name = str(path)
    if name.endswith(".toml") and "/" not in name:
        name = name[:-5]
    if "/" not in name and "\\" not in name and name in scenario_names():
        res = resources.files("ammr.plant_models").joinpath(_SCENARIO_DIR, f"{name}.toml")
        return loads_scenario(res.read_text(encoding="utf-8"), f"<shipped scenario {name}>", spec)
    raise ConfigError(f"no scenario file {str(path)!r} (shipped scenarios: {', '.join(scenario_names()) or 'none'})",
                      field="path", value=str(path))


def loads_scenario(text: str, source: str = "<scenario>", spec: Spec | None = None) -> FaultSchedule:
    """Parse a scenario from TOML text (see :func:`load_scenario`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}", field="path", value=source) from None
    for key in data:
        if key not in _TOP_KEYS:
            hint = " (faults are [[fault]] tables)" if key in ("faults", "kind", "target") else ""
            raise ConfigError(f"{source}: unknown key {key!r}{hint} (keys: {', '.join(_TOP_KEYS)})", field=key,
                              value=data[key])
    version = data.get("version")
    if version != SCENARIO_VERSION or isinstance(version, bool):
        raise ConfigError(f"{source}: version = {version!r}: this ammr reads scenario version {SCENARIO_VERSION}"
                          + (" (missing)" if version is None else ""), field="version", value=version)
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ConfigError(f"{source}: {key} = {data[key]!r} must be a string", field=key, value=data[key])
    tables = data.get("fault", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(f"{source}: fault must be an array of tables ([[fault]])", field="fault", value=tables)
    spec = spec if spec is not None else _default_spec()
    faults = []
    for i, table in enumerate(tables):
        where = f"fault[{i}]"
        for key, value in table.items():
            if key not in _FAULT_KEYS:
                raise ConfigError(f"{source}: {where}.{key} = {value!r}: unknown key (keys: {', '.join(_FAULT_KEYS)})",
                                  field=f"{where}.{key}", value=value)
            what, ok = _FAULT_KEYS[key]
            if not ok(value):
                raise ConfigError(f"{source}: {where}.{key} = {value!r} must be {what}", field=f"{where}.{key}",
                                  value=value)
        for key in ("kind", "target"):
            if key not in table:
                raise ConfigError(f"{source}: {where} has no {key}", field=f"{where}.{key}", value=None)
        try:
            faults.append(check_fault(Fault(**table), spec))
        except InputError as exc:
            key = exc.field or "kind"
            raise ConfigError(f"{source}: {where}.{key} = {exc.value!r}: {exc}", field=f"{where}.{key}",
                              value=exc.value) from None
    return FaultSchedule(tuple(faults), data.get("name", ""), data.get("description", ""), source)


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    return str(v)


def dump_scenario(schedule: FaultSchedule | Iterable[Fault], *, name: str | None = None,
                  description: str | None = None) -> str:
    """TOML text of a scenario (``loads_scenario(dump_scenario(s)).faults == s.faults``)."""
    if not isinstance(schedule, FaultSchedule):
        schedule = FaultSchedule(tuple(schedule))
    name = schedule.name if name is None else name
    description = schedule.description if description is None else description
    lines = [f"version = {SCENARIO_VERSION}"]
    if name:
        lines.append(f"name = {_toml_value(name)}")
    if description:
        lines.append(f"description = {_toml_value(description)}")
    for f in schedule.faults:
        lines += ["", "[[fault]]"]
        for fl in fields(Fault):
            v = getattr(f, fl.name)
            if v is not None:
                lines.append(f"{fl.name} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"

