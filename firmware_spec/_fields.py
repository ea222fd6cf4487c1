"""Typed reads from parsed TOML tables, each failure naming the file, the key and the value.

A spec or config file is user input: a wrong type, a missing key or an out-of-range number
raises one :class:`~ammr.errors.ConfigError` that says ``file: key = value: what is wrong``.
"""

from __future__ import annotations

import builtins  # the annotations below the methods named str/int/float
import math
from collections.abc import Mapping, Sequence
from typing import Any

from ammr.errors import ConfigError

_MISSING = object()


class Table:
    """A TOML table that remembers where it came from (``source`` and a dotted ``path``)."""

    __slots__ = ("data", "source", "path")

    def __init__(self, data: Mapping[str, Any], source: str, path: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: {path or '<top>'} must be a table, got {data!r}",
                              field=path, value=data)
        self.data = data
        self.source = source
        self.path = path

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, value: Any, why: str) -> ConfigError:
        return ConfigError(f"{self.source}: {self.key(name)} = {value!r}: {why}",
                           field=self.key(name), value=value)

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def keys(self) -> list[str]:
        return list(self.data.keys())

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        if name not in self.data:
            if default is _MISSING:
                raise ConfigError(f"{self.source}: missing key {self.key(name)}", field=self.key(name))
            return default
        return self.data[name]

    def table(self, name: str, default: Any = _MISSING) -> "Table":
        value = self.raw(name, {} if default is not _MISSING else _MISSING)
        return Table(value, self.source, self.key(name)) if isinstance(value, Mapping) else \
            _raise(self.error(name, value, "must be a table"))

    def tables(self, name: str) -> list["Table"]:
        value = self.raw(name)
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise self.error(name, value, "must be an array of tables")
        return [Table(v, self.source, f"{self.key(name)}[{i}]") for i, v in enumerate(value)]

    def float(self, name: str, default: Any = _MISSING, *, min: float | None = None,
              max: float | None = None, positive: bool = False) -> float:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(name, value, "must be a number")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond any double
            raise self.error(name, value, "must be finite") from None
        if not math.isfinite(value):
            raise self.error(name, value, "must be finite")
        if positive and value <= 0:
            raise self.error(name, value, "must be > 0")
        if min is not None and value < min:
            raise self.error(name, value, f"must be >= {min}")
        if max is not None and value > max:
            raise self.error(name, value, f"must be <= {max}")
        return value

    def int(self, name: str, default: Any = _MISSING, *, min: int | None = None,
            max: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, value, "must be an integer")
        if min is not None and value < min:
            raise self.error(name, value, f"must be >= {min}")
        if max is not None and value > max:
            raise self.error(name, value, f"must be <= {max}")
        return value

    def bool(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, value, "must be true or false")
        return value

    def str(self, name: str, default: Any = _MISSING, *, choices: Sequence[str] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, value, "must be a string")
        if choices is not None and value not in choices:
            raise self.error(name, value, f"must be one of {', '.join(choices)}")
        return value

    def floats(self, name: builtins.str, length: builtins.int | None = None,
               default: Any = _MISSING) -> tuple[builtins.float, ...]:
        value = self.raw(name, default)
        if (not isinstance(value, list) or
                not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise self.error(name, value, "must be an array of numbers")
        if length is not None and len(value) != length:
            raise self.error(name, value, f"must have {length} elements, has {len(value)}")
        try:
            floats = tuple(float(v) for v in value)
        except OverflowError:  # an integer beyond any double
            raise self.error(name, value, "must be finite") from None
        if not all(math.isfinite(v) for v in floats):
            raise self.error(name, value, "must be finite")
        return floats

    def strs(self, name: builtins.str, default: Any = _MISSING) -> tuple[builtins.str, ...]:
        value = self.raw(name, default)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.error(name, value, "must be an array of strings")
        return tuple(value)

    def unknown_keys(self, allowed: Sequence[builtins.str]) -> None:
        """Reject typos: a key the schema does not know is an error, not silently ignored."""
        extra = [k for k in self.data if k not in allowed]
        if extra:
            raise self.error(extra[0], self.data[extra[0]], f"unknown key (known: {', '.join(allowed)})")


def _raise(exc: Exception) -> Any:
    raise exc
