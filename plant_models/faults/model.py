"""The fault as data: :class:`Fault` (what, on what, when, for how long, with which parameters),
the :class:`FaultEvent` an injector logs and the :class:`FaultSchedule` a scenario gives.

The parameters every kind may take are one table (:data:`PARAMS_BY_NAME`): each :class:`Param`
says how it is checked, read from the compact syntax, read from TOML and written back. Which of
them a kind takes, and its own rules, belong to the kind (:mod:`.kinds`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from ammr.errors import InputError

__all__ = ["Param", "PARAMS_BY_NAME", "PARAM_NAMES", "Fault", "FaultEvent", "FaultSchedule", "is_int", "is_num"]


def is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# -- reading parameter values from the compact syntax (``whole`` is the fault's text, for errors)

_SECONDS = re.compile(r"^(\d+(?:\.\d*)?|\.\d+)(?:[eE]-?\d+)?(ms|s)?$")


def text_seconds(text: str, what: str, whole: str) -> float:
    t = text.strip()
    m = _SECONDS.match(t)
    if not m:
        raise InputError(f"fault {whole!r}: {what} {text!r} is not a time (seconds like 1.5, 1.5s or 250ms)",
                         field=what, value=text)
    unit = m.group(2)
    x = float(t[: len(t) - len(unit)] if unit else t)
    return x / 1000.0 if unit == "ms" else x


def text_int(text: str, what: str, whole: str) -> int:
    try:
        return int(text.strip(), 0)
    except ValueError:
        raise InputError(f"fault {whole!r}: {what} = {text!r} is not an integer", field=what, value=text) from None


def text_float(text: str, what: str, whole: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(f"fault {whole!r}: {what} = {text!r} is not a number", field=what, value=text) from None


def _text_name(text: str, what: str, whole: str) -> str:
    return text.strip()


def _fmt_float(v: Any) -> str:
    return repr(float(v))


@dataclass(frozen=True, slots=True)
class Param:
    """One fault parameter: ``check(where, value)`` returns the normalised value or raises
    :class:`~ammr.errors.InputError` naming it; ``parse`` reads it from the compact syntax;
    ``toml_ok``/``toml_what`` check its type in a scenario file; ``fmt`` writes it back."""

    name: str
    toml_what: str
    toml_ok: Callable[[Any], bool]
    parse: Callable[[str, str, str], Any]
    check: Callable[[str, Any], Any]
    fmt: Callable[[Any], str] = str
    aliases: tuple[str, ...] = ()


def _bad(where: str, name: str, value: Any, must: str) -> InputError:
    return InputError(f"{where}: {name} = {value!r} must be {must}", field=name, value=value)


def _check_sender(where: str, v: Any) -> Any:
    if not isinstance(v, str) or not v:
        raise _bad(where, "sender", v, "a node name")
    return v


def _check_probability(where: str, v: Any) -> float:
    if not is_num(v) or not 0.0 < v <= 1.0:
        raise _bad(where, "probability", v, "in (0, 1]")
    return float(v)


def _int_in(name: str, lo: int, hi: float, must: str) -> Callable[[str, Any], int]:
    def check(where: str, v: Any) -> int:
        if not is_int(v):
            raise _bad(where, name, v, "an integer")
        if not lo <= v <= hi:
            raise _bad(where, name, v, must)
        return v

    return check


def _check_delay(where: str, v: Any) -> float:
    # The kind decides whether 0 is allowed (delay: no; duplicate: yes, meaning "at once").
    if not is_num(v) or not math.isfinite(v) or v < 0:
        raise _bad(where, "delay_s", v, "a time >= 0 s")
    return float(v)


#: Every parameter a fault kind may take, in the order they are written.
PARAMS_BY_NAME: dict[str, Param] = {p.name: p for p in (
    Param("sender", "a node name", lambda v: isinstance(v, str), _text_name, _check_sender, aliases=("from",)),
    Param("probability", "a number", is_num, text_float, _check_probability, _fmt_float, aliases=("p",)),
    Param("seed", "an integer", is_int, text_int, _int_in("seed", 0, math.inf, ">= 0")),
    Param("delay_s", "a number of seconds", is_num, text_seconds, _check_delay, _fmt_float, aliases=("delay",)),
    Param("copies", "an integer", is_int, text_int, _int_in("copies", 1, 100, "1..100")),
    Param("byte", "an integer", is_int, text_int, _int_in("byte", 0, 7, "0..7")),
    Param("mask", "an integer", is_int, text_int, _int_in("mask", 1, 0xFF, "0x01..0xFF"), lambda v: f"0x{v:02X}"),
    Param("value", "an integer", is_int, text_int, _int_in("value", 0, math.inf, ">= 0")),
)}
PARAM_NAMES = tuple(PARAMS_BY_NAME)


# ---------------------------------------------------------------------------------------------
# The fault

@dataclass(frozen=True, slots=True)
class Fault:
    """One scheduled fault (see the package docstring for the kinds and targets).

    Start: ``at_s`` (seconds on the runner's clock) or ``after_frames`` (after the N-th frame of
    ``count``: a frame name/family/ID, default the fault's own target frames); neither: at 0.
    End: ``duration_s`` seconds after the start and/or after ``frames`` affected frames (frame
    kinds); neither: permanent, until :meth:`FaultInjector.clear`. ``reset`` is instantaneous.
    Parameters (``None``: the default; which a kind takes: ``PARAMS``): ``sender`` (frames from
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
        from ammr.plant_models.faults.kinds import KIND_TABLE, KINDS

        kind = self.kind
        k = KIND_TABLE.get(kind) if isinstance(kind, str) else None
        if k is None:
            raise InputError(f"unknown fault kind {kind!r} (kinds: {', '.join(KINDS)})", field="kind", value=kind)
        target = self.target
        if is_int(target):
            object.__setattr__(self, "target", target := str(target))
        if not isinstance(target, str) or not target.strip():
            raise InputError(f"{kind}: target = {target!r} must be a non-empty name", field="target", value=target)
        if target != target.strip():
            object.__setattr__(self, "target", target.strip())
        where = f"{kind}:{self.target}"
        if self.at_s is not None and self.after_frames is not None:
            raise InputError(f"{where}: give at_s or after_frames, not both", field="at_s", value=self.at_s)
        if self.at_s is not None:
            if not is_num(self.at_s) or not math.isfinite(self.at_s) or self.at_s < 0:
                raise InputError(f"{where}: at_s = {self.at_s!r} must be a time >= 0 s", field="at_s", value=self.at_s)
            object.__setattr__(self, "at_s", float(self.at_s))
        if self.after_frames is not None and (not is_int(self.after_frames) or self.after_frames < 1):
            raise InputError(f"{where}: after_frames = {self.after_frames!r} must be an integer >= 1",
                             field="after_frames", value=self.after_frames)
        if self.count is not None:
            if self.after_frames is None:
                raise InputError(f"{where}: count = {self.count!r} needs after_frames", field="count", value=self.count)
            if is_int(self.count):
                object.__setattr__(self, "count", str(self.count))
            if not isinstance(self.count, str) or not self.count:
                raise InputError(f"{where}: count = {self.count!r} must be a frame name, family or ID",
                                 field="count", value=self.count)
        if self.duration_s is not None:
            if not is_num(self.duration_s) or not (self.duration_s > 0 and math.isfinite(self.duration_s)):
                raise InputError(f"{where}: duration_s = {self.duration_s!r} must be a time > 0 s "
                                 "(leave it out for a permanent fault)", field="duration_s", value=self.duration_s)
            object.__setattr__(self, "duration_s", float(self.duration_s))
        if self.frames is not None:
            if not k.counted:
                counted = [name for name, kk in KIND_TABLE.items() if kk.counted]
                raise InputError(f"{where}: frames = {self.frames!r}: only frame faults "
                                 f"({', '.join(counted)}) end after a number of frames", field="frames",
                                 value=self.frames)
            if not is_int(self.frames) or self.frames < 1:
                raise InputError(f"{where}: frames = {self.frames!r} must be an integer >= 1",
                                 field="frames", value=self.frames)
        if k.instantaneous and (self.duration_s is not None or self.frames is not None):
            raise InputError(f"{where}: a {kind} is instantaneous, it takes no duration",
                             field="duration_s", value=self.duration_s)
        for name in PARAM_NAMES:
            v = getattr(self, name)
            if v is None:
                continue
            if name not in k.params:
                raise InputError(f"{where}: {kind} takes no parameter {name!r} "
                                 f"({'takes: ' + ', '.join(k.params) if k.params else 'takes none'})",
                                 field=name, value=v)
            object.__setattr__(self, name, PARAMS_BY_NAME[name].check(where, v))
        k.check_params(self, where)

    @property
    def start_s(self) -> float | None:
        """The scheduled start time, None if the start is by frame count."""
        if self.after_frames is not None:
            return None
        return 0.0 if self.at_s is None else self.at_s

    @property
    def params(self) -> dict[str, Any]:
        """The parameters that are set (not None)."""
        return {n: getattr(self, n) for n in PARAM_NAMES if getattr(self, n) is not None}

    def __str__(self) -> str:
        from ammr.plant_models.faults.parser import format_fault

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
