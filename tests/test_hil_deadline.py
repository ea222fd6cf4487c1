"""Every HIL test has a deadline (pytest-timeout through the HIL plugin's --hil-timeout)."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)


def test_a_hil_test_over_its_deadline_fails_instead_of_hanging():
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--pyargs",
                        "ammr.hil_tests.test_timing", "-k", "stuffing", "--hil-timeout", "0.05"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "Timeout" in r.stdout + r.stderr
