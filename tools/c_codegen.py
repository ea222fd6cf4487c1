"""C sources for the STM32 side, generated from the same DBC (filled in by the C cross-check work)."""

from __future__ import annotations

from collections.abc import Callable

from ammr.firmware_spec.spec import Spec


def c_files(spec: Spec) -> dict[str, Callable[[], str]]:
    return {}
