"""protocol/ is pure: no bus, no threads, no sockets, no clocks, no event loops, no serial ports.

The check parses every module of the package (and the code the codec generates at run time)
rather than importing it, so a lazy import inside a function counts too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import ammr.protocol

FORBIDDEN = {"can", "threading", "socket", "time", "asyncio", "select", "serial", "_thread", "multiprocessing",
             "concurrent", "selectors", "datetime"}
PROTOCOL_DIR = Path(ammr.protocol.__file__).resolve().parent
MODULES = sorted(PROTOCOL_DIR.rglob("*.py"))


def imported_modules(tree: ast.AST) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                names.add(node.module)
        elif isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) in (
                "__import__", "import_module"):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                names.add(node.args[0].value)
    return names


def test_the_package_has_modules() -> None:
    assert {p.name for p in MODULES} >= {"__init__.py", "codec.py", "crc.py", "e2e.py", "messages.py"}


@pytest.mark.parametrize("path", MODULES, ids=[p.name for p in MODULES])
def test_no_io_imports(path: Path) -> None:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    bad = {m for m in imported_modules(tree) if m.split(".")[0] in FORBIDDEN}
    assert not bad, f"{path.name} imports {sorted(bad)}; protocol/ must stay sans-IO"


def test_the_checker_itself_catches_an_import() -> None:
    tree = ast.parse("def f():\n    import time\n    from can.interfaces import x\n    __import__('socket')\n")
    assert {m.split(".")[0] for m in imported_modules(tree)} == {"time", "can", "socket"}


def test_generated_code_imports_nothing(codec) -> None:
    for name in codec.spec.frames:
        tree = ast.parse(codec.source(name))
        assert not imported_modules(tree), name
        assert not any(isinstance(n, (ast.Import, ast.ImportFrom)) for n in ast.walk(tree)), name
