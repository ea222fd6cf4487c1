"""The one exception hierarchy of ammr-hil, rooted at :class:`AmmrError`.

As in h11, protocol errors split into *local* (our code broke the contract: it tried to
encode a value the spec does not allow) and *remote* (the peer did: a frame from the bus that
does not decode, or fails its E2E check). A bug in our code must never look like bad firmware,
or the reverse.

Every error that concerns a piece of input names it: ``field`` (a signal, config key or
argument), ``value`` and, for frames, ``frame_id``. The message says the same in words.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "AmmrError",
    "ConfigError",
    "SpecError",
    "InputError",
    "ProtocolError",
    "LocalProtocolError",
    "RemoteProtocolError",
    "EncodeError",
    "DecodeError",
    "OutOfRangeError",
    "UnknownFrameError",
    "DlcError",
    "E2EError",
    "CrcError",
    "SequenceError",
    "KinematicsError",
    "UnreachableError",
    "SingularityError",
    "BranchFlipError",
    "TransportError",
    "FmuError",
]


class AmmrError(Exception):
    """Root of every error ammr-hil raises on purpose.

    ``field`` and ``value`` name the offending input when there is one.
    """

    def __init__(self, message: str, *, field: str | None = None, value: Any = None) -> None:
        super().__init__(message)
        self.field = field
        self.value = value


class ConfigError(AmmrError, ValueError):
    """A configuration file or option is invalid (names the file/key and the value)."""


class SpecError(ConfigError):
    """The firmware spec is inconsistent. ``problems`` lists every problem found."""

    def __init__(self, problems: list[str] | str, **kwargs: Any) -> None:
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        text = problems[0] if len(problems) == 1 else (
            f"{len(problems)} problems in the firmware spec:\n" + "\n".join(f"  - {p}" for p in problems)
        )
        super().__init__(text, **kwargs)


class InputError(AmmrError, ValueError):
    """Bad input through the API or the command line (a NaN twist, a negative period, ...)."""


class ProtocolError(AmmrError):
    """A frame could not be encoded or decoded. ``frame_id`` is the arbitration ID, if known."""

    def __init__(self, message: str, *, frame_id: int | None = None, **kwargs: Any) -> None:
        super().__init__(message, **kwargs)
        self.frame_id = frame_id


class LocalProtocolError(ProtocolError):
    """*We* broke the contract: a bug or bad input on this side, never the peer's fault."""


class RemoteProtocolError(ProtocolError):
    """The *peer* (or the bus) broke the contract: a frame that cannot be accepted."""


class EncodeError(LocalProtocolError, ValueError):
    """A value cannot be put on the wire: outside its signal's range, NaN, wrong type."""


class DecodeError(RemoteProtocolError):
    """A received frame does not decode."""


class OutOfRangeError(DecodeError):
    """A received signal's value lies outside its DBC range [min|max]: the frame is rejected
    whole. ``field`` is the signal, ``value`` its physical value, ``raw`` the integer on the
    wire. A value the peer's encoder could never have produced (a firmware or bus fault)."""

    def __init__(self, message: str, *, raw: int | None = None, **kwargs: Any) -> None:
        super().__init__(message, **kwargs)
        self.raw = raw


class UnknownFrameError(DecodeError):
    """A received arbitration ID is not in the spec."""


class DlcError(DecodeError):
    """A received frame has the wrong data length for its ID."""


class E2EError(RemoteProtocolError):
    """A received command frame fails its end-to-end protection check."""

    def __init__(self, message: str, *, status: Any = None, **kwargs: Any) -> None:
        super().__init__(message, **kwargs)
        self.status = status


class CrcError(E2EError):
    """The CRC-8 over data ID and payload does not match: the frame is corrupt or misrouted."""


class SequenceError(E2EError):
    """The alive counter is repeated or jumped too far (``lost`` frames missing)."""

    def __init__(self, message: str, *, lost: int = 0, **kwargs: Any) -> None:
        super().__init__(message, **kwargs)
        self.lost = lost


class KinematicsError(AmmrError, ValueError):
    """A kinematic request cannot be met."""


class UnreachableError(KinematicsError):
    """A pose is outside the arm's workspace; ``distance_m`` says how far out of reach."""

    def __init__(self, message: str, *, distance_m: float = 0.0, **kwargs: Any) -> None:
        super().__init__(message, **kwargs)
        self.distance_m = distance_m


class SingularityError(KinematicsError):
    """A request needs a unique answer at a configuration that has none."""


class BranchFlipError(KinematicsError):
    """The best IK candidate would move a joint by more than the allowed step."""

    def __init__(self, message: str, *, joint: int = -1, step_rad: float = 0.0, **kwargs: Any) -> None:
        super().__init__(message, **kwargs)
        self.joint = joint
        self.step_rad = step_rad


class TransportError(AmmrError):
    """A bus, serial port or network link failed (open, send, receive)."""


class FmuError(ConfigError):
    """An FMU cannot be used: missing file, wrong FMI kind or version, variables not found."""
