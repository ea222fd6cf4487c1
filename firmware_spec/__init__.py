"""The contract with the firmware: frames and signals (DBC), behaviour and robot geometry (TOML).

The shipped files are package data, found through :mod:`importlib.resources`; every loader
also takes a user's file instead. Nothing else in ammr-hil hard-codes an ID, a scale factor, a
rate, a timeout, a limit or a dimension: it reads them from here.
"""

from __future__ import annotations

from pathlib import Path

from ammr.errors import ConfigError, SpecError
from ammr.resources import read_toml, shipped
from ammr.firmware_spec.robot import RobotSpec, parse_robot

__all__ = ["RobotSpec", "Spec", "FrameSpec", "SignalSpec", "load_robot", "load_spec", "check_spec",
           "default_spec", "resource_text", "resource_path", "load_toml"]

DEFAULT_ROBOT = "robot.toml"


def resource_path(name: str):
    """A Traversable for one of the shipped spec files (``ammr.dbc``, ``behaviour.toml``, ...)."""
    return shipped(__name__, name)


def resource_text(name: str) -> str:
    return resource_path(name).read_text(encoding="utf-8")


def load_toml(path: str | Path | None, default: str) -> tuple[dict, str]:
    """Parse a TOML file (or the shipped ``default``); returns (data, source name for messages)."""
    return read_toml(path, __name__, default)


def load_robot(path: str | Path | None = None) -> RobotSpec:
    """The robot geometry from ``path``, or the embedded default (UR5 arm on a mecanum base).
    A bad file raises one :class:`~ammr.errors.SpecError` naming the file, the key and the value."""
    try:
        data, source = load_toml(path, DEFAULT_ROBOT)
        return parse_robot(data, source)
    except SpecError:
        raise
    except ConfigError as exc:
        raise SpecError(str(exc), field=exc.field, value=exc.value) from None


_DEFAULT: "Spec | None" = None


def default_spec() -> "Spec":
    """The embedded spec, loaded and checked once per process (it is immutable)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_spec()
    return _DEFAULT


from ammr.firmware_spec.spec import FrameSpec, SignalSpec, Spec, check_spec, load_spec  # noqa: E402
