"""The compact syntax of a fault, ``KIND:TARGET[@START][+DURATION][,key=value...]`` (the CLI's
``--fault``), both ways, and :func:`check_fault` (a fault's targets against a spec). The kinds
and their parameters come from the tables (:mod:`.kinds`, :mod:`.model`)."""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Any

from ammr.errors import InputError
from ammr.firmware_spec.spec import Spec
from ammr.plant_models.faults.kinds import KIND_TABLE, KINDS
from ammr.plant_models.faults.model import PARAMS_BY_NAME, Fault, FaultSchedule, text_int, text_seconds
from ammr.plant_models.faults.targets import default_spec, frames_of, node_of

__all__ = ["parse_fault", "parse_faults", "format_fault", "check_fault", "SYNTAX"]

SYNTAX = "KIND:TARGET[@START][+DURATION][,key=value...]"
_BODY = re.compile(r"^(?P<target>[^@+]+?)\s*(?:@\s*(?P<start>[^+]+?))?\s*(?:\+\s*(?P<dur>.+?))?\s*$")
_ALIASES = {alias: p.name for p in PARAMS_BY_NAME.values() for alias in p.aliases}


def check_fault(fault: Fault, spec: Spec | None = None) -> Fault:
    """Check ``fault``'s targets (and frame-dependent parameters) against ``spec`` (default: the
    shipped one); returns the fault or raises :class:`~ammr.errors.InputError` naming what is wrong."""
    spec = spec if spec is not None else default_spec()
    kind = KIND_TABLE[fault.kind]
    if fault.sender is not None:
        node_of(spec, fault.sender, "sender")
    if fault.count is not None:
        frames_of(spec, fault.count, "count")
    kind.check_target(spec, fault)
    if fault.after_frames is not None and fault.count is None and not kind.frame_target(spec, fault):
        raise InputError(f"{fault.kind}:{fault.target}: a start by frame count needs the frame to count "
                         f"(e.g. @WheelCommand#{fault.after_frames}, or count = \"WheelCommand\")",
                         field="count", value=None)
    return fault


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
        raise InputError(f"fault {text!r}: must be a string {SYNTAX}", field="fault", value=text)
    whole = text.strip()
    kind, sep, rest = whole.partition(":")
    kind = kind.strip()
    if not sep or not kind:
        raise InputError(f"fault {whole!r}: expected {SYNTAX} (kinds: {', '.join(KINDS)})", field="fault",
                         value=text)
    if kind not in KIND_TABLE:
        raise InputError(f"fault {whole!r}: unknown kind {kind!r} (kinds: {', '.join(KINDS)})", field="kind",
                         value=kind)
    body, *pairs = rest.split(",")
    m = _BODY.match(body)
    if not m:
        raise InputError(f"fault {whole!r}: expected {SYNTAX}", field="fault", value=text)
    kw: dict[str, Any] = {}
    start, dur = m.group("start"), m.group("dur")
    if start is not None:
        frame, hash_, n = start.partition("#")
        if hash_:
            kw["after_frames"] = text_int(n, "after_frames", whole)
            if frame.strip():
                kw["count"] = frame.strip()
        else:
            kw["at_s"] = text_seconds(start, "start", whole)
    if dur is not None:
        if dur.startswith("#"):
            kw["frames"] = text_int(dur[1:], "frames", whole)
        else:
            kw["duration_s"] = text_seconds(dur, "duration", whole)
    for pair in pairs:
        key, eq, value = pair.partition("=")
        key = key.strip()
        key = _ALIASES.get(key, key)
        if not eq or key not in PARAMS_BY_NAME:
            raise InputError(f"fault {whole!r}: {pair.strip()!r} is not key=value with a known key "
                             f"(keys of {kind}: {', '.join(KIND_TABLE[kind].params) or 'none'})",
                             field=key or "fault", value=pair)
        if key in kw:
            raise InputError(f"fault {whole!r}: {key} given twice", field=key, value=value)
        kw[key] = PARAMS_BY_NAME[key].parse(value, key, whole)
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
        s += f",{name}={PARAMS_BY_NAME[name].fmt(v)}"
    return s
