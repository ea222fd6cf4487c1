"""The type check, as a test: mypy over the cores of the ``ammr.*`` namespace (see
tests/support_mypy.py for why it needs a shim), so ``.ci/run``'s pytest runs it."""

from __future__ import annotations

import pytest

from support_mypy import CHECKED, run_mypy


def test_mypy_passes_on_the_cores(tmp_path):
    pytest.importorskip("mypy", reason="mypy is in the dev extras (pip install -e '.[dev]')")
    proc = run_mypy(CHECKED, shim=tmp_path / "shim", cache_dir=tmp_path / "cache")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success: no issues found" in proc.stdout


def test_mypy_sees_the_namespace_and_fails_on_a_type_error(tmp_path):
    # The check can fail: a module of the namespace with a wrong type is reported, and the
    # names it imports from other layers (through the shim) resolve.
    pytest.importorskip("mypy", reason="mypy is in the dev extras (pip install -e '.[dev]')")
    bad = tmp_path / "bad.py"
    bad.write_text("from ammr.protocol.codec import Codec\nfrom ammr.clock import Ticker\n\n"
                   "x: int = Ticker(0.01).due_s\nCodec.encode(Codec(), 3)\n", encoding="utf-8")
    proc = run_mypy([str(bad)], shim=tmp_path / "shim", cache_dir=tmp_path / "cache")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert 'Incompatible types in assignment (expression has type "float", variable has type "int")' in proc.stdout
    assert "Cannot find implementation or library stub" not in proc.stdout
