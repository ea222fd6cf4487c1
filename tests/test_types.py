"""The type check, as a test: mypy over the cores of the ``ammr.*`` namespace (see
tests/support_mypy.py for why it needs a shim), so ``.ci/run``'s pytest runs it."""

from __future__ import annotations

import os

import pytest

from support_mypy import CHECKED, run_mypy


@pytest.fixture(scope="module")
def where(tmp_path_factory):
    """One shim and one cache for both tests (the second reuses the first's analysis)."""
    try:
        import mypy  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("mypy is missing: it is in the dev extras (pip install -e '.[dev]')")
        pytest.skip("mypy is in the dev extras (pip install -e '.[dev]')")
    d = tmp_path_factory.mktemp("mypy")
    return {"shim": d / "shim", "cache_dir": d / "cache"}


def test_mypy_passes_on_the_cores(where):
    proc = run_mypy(CHECKED, **where)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success: no issues found" in proc.stdout


def test_mypy_sees_the_namespace_and_fails_on_a_type_error(where, tmp_path):
    # The check can fail: a module with a wrong type is reported, and the names it imports from
    # the namespace (through the shim) resolve.
    bad = tmp_path / "bad.py"
    bad.write_text("from ammr.protocol.codec import Codec\nfrom ammr.clock import Ticker\n\n"
                   "x: int = Ticker(0.01).due_s\nCodec.encode(Codec(), 3)\n", encoding="utf-8")
    proc = run_mypy([str(bad)], **where)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert 'Incompatible types in assignment (expression has type "float", variable has type "int")' in proc.stdout
    assert "Cannot find implementation or library stub" not in proc.stdout
