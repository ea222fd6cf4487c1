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

Kinds (``KINDS``; each is one class in :mod:`.kinds`, registered in ``KIND_TABLE``):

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
- ``silence`` on a plant node uses its ``set_silenced`` hook (it runs, but sends nothing); on
  another node (the host) every frame it sends is dropped.
- The counter a ``freeze_counter`` writes, and its CRC, come from the codec
  (:class:`~.kinds.CounterWriter`): there is no second E2E writer.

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

The package: :mod:`.model` (the fault, its parameters, the event and schedule), :mod:`.targets`
(targets against the spec), :mod:`.kinds` (the table of kinds), :mod:`.parser` (the compact
syntax), :mod:`.scenarios` (TOML files) and :mod:`.injector` (the runner's filter). Everything
public is importable from ``ammr.plant_models.faults``.

Pure and deterministic: no clock, no I/O; a probabilistic fault draws from its own
``random.Random(seed)`` (default seed 0), so the same run gives the same frames.
"""

from __future__ import annotations

from ammr.plant_models.faults.injector import FaultInjector
from ammr.plant_models.faults.kinds import (FRAME_KINDS, KIND_TABLE, KINDS, NODE_KINDS, PARAMS, PHYSICS_KINDS,
                                            FaultKind)
from ammr.plant_models.faults.model import Fault, FaultEvent, FaultSchedule
from ammr.plant_models.faults.parser import check_fault, format_fault, parse_fault, parse_faults
from ammr.plant_models.faults.scenarios import (SCENARIO_VERSION, dump_scenario, load_scenario, loads_scenario,
                                                scenario_names)

__all__ = [
    "KINDS", "FRAME_KINDS", "NODE_KINDS", "PHYSICS_KINDS", "PARAMS", "KIND_TABLE", "FaultKind", "Fault", "FaultEvent",
    "FaultSchedule", "FaultInjector", "parse_fault", "parse_faults", "format_fault", "check_fault", "load_scenario",
    "loads_scenario", "dump_scenario", "scenario_names", "SCENARIO_VERSION",
]
