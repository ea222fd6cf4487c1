"""The raw frame every layer passes around, and the sans-IO endpoint interface.

A :class:`Frame` is what a CAN controller sees: an 11-bit arbitration ID, the payload, the time
it was received (or queued, for a frame being sent) and the bus it travels on. Runners move
frames between endpoints and a bus; endpoints never touch a bus or a clock themselves.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

__all__ = ["Frame", "Endpoint"]


class Frame(NamedTuple):
    """A classic CAN data frame. ``timestamp_s`` is the runner's clock: reception time (end of
    frame) for received frames, queueing time for frames handed to a runner."""

    arbitration_id: int
    data: bytes
    timestamp_s: float = 0.0
    channel: str = "can0"


@runtime_checkable
class Endpoint(Protocol):
    """A sans-IO participant on the bus: an emulated board, or the bridge core.

    - ``on_frame(frame)``: a frame arrived at ``frame.timestamp_s`` (never earlier than the
      time of the previous call to either method);
    - ``poll(t_s)``: advance the endpoint's timers to ``t_s`` and return the frames it sends now;
    - ``next_wakeup_s()``: the earliest time ``poll`` has work to do (``math.inf`` if none).
    - ``name``: the node name; ``channels``: the buses it is attached to.
    """

    name: str
    channels: tuple[str, ...]

    def on_frame(self, frame: Frame) -> None: ...

    def poll(self, t_s: float) -> list[Frame]: ...

    def next_wakeup_s(self) -> float: ...
