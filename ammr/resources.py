"""One loader for "a user's file, or the file we ship": every loader of data (the spec's TOML,
the radiation field, the fault scenarios) reads through :func:`read_resource`, so the errors
(a file that cannot be read, not UTF-8, not TOML) say the same thing the same way everywhere.

Shipped files are package data, found through :mod:`importlib.resources` (they may live in a
wheel or a zip, not on disk). No core calls this: loading is done at set-up, by the caller.
"""

from __future__ import annotations

import contextlib
import tomllib
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any

from ammr.errors import ConfigError

__all__ = ["read_resource", "read_toml", "resource_file", "source_name", "shipped", "shipped_names"]


def shipped(package: str, *parts: str) -> Any:
    """A Traversable for the shipped file ``parts`` of ``package`` (e.g. ``"ammr.firmware_spec", "ammr.dbc"``)."""
    return resources.files(package).joinpath(*parts)


def shipped_names(package: str, folder: str, suffix: str) -> list[str]:
    """Names (without ``suffix``) of the shipped files in ``folder`` of ``package``."""
    d = shipped(package, folder)
    try:
        return sorted(p.name[: -len(suffix)] for p in d.iterdir() if p.name.endswith(suffix))
    except (FileNotFoundError, NotADirectoryError):  # pragma: no cover - a broken install
        return []


def source_name(path: str | Path | None, name: str) -> str:
    """How messages name the user's file ``path``, or (None) the shipped file ``name``."""
    return f"<embedded {name}>" if path is None else str(path)


@contextlib.contextmanager
def resource_file(path: str | Path | None, package: str, *parts: str) -> Iterator[Path]:
    """A real file for the user's ``path`` or the shipped file ``parts`` of ``package`` (extracted
    while the block runs if the package is not on disk): for libraries that take a file name."""
    if path is not None:
        yield Path(path)
        return
    with resources.as_file(shipped(package, *parts)) as p:
        yield Path(p)


def read_resource(path: str | Path | None, package: str, *parts: str, what: str = "") -> tuple[bytes, str]:
    """The bytes of the user's file ``path``, or (``path`` None) of the shipped file ``parts`` of
    ``package``; and the source name for messages (the path, or ``<embedded NAME>``). A file that
    cannot be read raises :class:`~ammr.errors.ConfigError` ``cannot read [what ]PATH: why``."""
    if path is None:
        return shipped(package, *parts).read_bytes(), source_name(None, parts[-1])
    p = Path(path)
    try:
        return p.read_bytes(), str(p)
    except OSError as exc:
        raise ConfigError(f"cannot read {what + ' ' if what else ''}{p}: {exc.strerror or exc}", field="path",
                          value=str(p)) from None


def decode_utf8(data: bytes, source: str) -> str:
    """``data`` as UTF-8, or a :class:`~ammr.errors.ConfigError` saying where the first bad byte is."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(f"{source}: not UTF-8 (TOML files are UTF-8): byte 0x{data[exc.start]:02X} at line {line}, "
                          f"column {col}", field="path", value=source) from None


def parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}", field="path", value=source) from None


def read_toml(path: str | Path | None, package: str, *parts: str, what: str = "") -> tuple[dict[str, Any], str]:
    """:func:`read_resource`, then UTF-8 and TOML: ``(data, source)``; every failure is one
    :class:`~ammr.errors.ConfigError` naming the source."""
    data, source = read_resource(path, package, *parts, what=what)
    return parse_toml(decode_utf8(data, source), source), source
