"""Scenario files (TOML): a versioned list of ``[[fault]]`` tables, both ways. The keys a fault
table takes are the schedule's (kind, target, start, end) and the parameters' table."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import fields
from pathlib import Path
from typing import Any

from ammr.errors import ConfigError, InputError
from ammr.firmware_spec.spec import Spec
from ammr.plant_models.faults.model import PARAMS_BY_NAME, Fault, FaultSchedule, is_int, is_num
from ammr.plant_models.faults.parser import check_fault
from ammr.plant_models.faults.targets import default_spec
from ammr.resources import decode_utf8, parse_toml, read_resource, shipped_names

__all__ = ["SCENARIO_VERSION", "load_scenario", "loads_scenario", "dump_scenario", "scenario_names"]

SCENARIO_VERSION = 1
_PACKAGE, _SCENARIO_DIR = "ammr.plant_models", "data/scenarios"

_FAULT_KEYS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "kind": ("a string", lambda v: isinstance(v, str)),
    "target": ("a string or an integer", lambda v: isinstance(v, str) or is_int(v)),
    "at_s": ("a number of seconds", is_num),
    "after_frames": ("an integer", is_int),
    "count": ("a frame name, family or ID", lambda v: isinstance(v, str) or is_int(v)),
    "duration_s": ("a number of seconds", is_num),
    "frames": ("an integer", is_int),
    **{p.name: (p.toml_what, p.toml_ok) for p in PARAMS_BY_NAME.values()},
}
_TOP_KEYS = ("version", "name", "description", "fault")


def scenario_names() -> list[str]:
    """The scenarios shipped in ``plant_models/data/scenarios`` (names without ``.toml``)."""
    return shipped_names(_PACKAGE, _SCENARIO_DIR, ".toml")


def load_scenario(path: str | Path, spec: Spec | None = None) -> FaultSchedule:
    """A scenario file, or a shipped scenario by name (``"watchdog"``, see :func:`scenario_names`).

    Errors are :class:`~ammr.errors.ConfigError` naming the file, the key (``fault[2].delay_s``)
    and the value.
    """
    p = Path(path)
    if p.is_file():
        data, source = read_resource(p, _PACKAGE, what="scenario")
        return loads_scenario(decode_utf8(data, source), source, spec)
    name = str(path)
    if name.endswith(".toml") and "/" not in name:
        name = name[:-5]
    if "/" not in name and "\\" not in name and name in scenario_names():
        data, _ = read_resource(None, _PACKAGE, _SCENARIO_DIR, f"{name}.toml")
        return loads_scenario(data.decode("utf-8"), f"<shipped scenario {name}>", spec)
    raise ConfigError(f"no scenario file {str(path)!r} (shipped scenarios: {', '.join(scenario_names()) or 'none'})",
                      field="path", value=str(path))


def loads_scenario(text: str, source: str = "<scenario>", spec: Spec | None = None) -> FaultSchedule:
    """Parse a scenario from TOML text (see :func:`load_scenario`)."""
    data = parse_toml(text, source)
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
    spec = spec if spec is not None else default_spec()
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
