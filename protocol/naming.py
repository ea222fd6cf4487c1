"""Names derived from the DBC, shared by the codec and the code generator."""

from __future__ import annotations

from ammr.firmware_spec.spec import SignalSpec

__all__ = ["camel", "enum_name"]


def camel(name: str) -> str:
    """``node_state`` -> ``NodeState``."""
    return "".join(part[:1].upper() + part[1:] for part in name.split("_"))


def enum_name(signal: SignalSpec) -> str:
    """The IntEnum a choice signal decodes to: its name in CamelCase."""
    return camel(signal.name)
