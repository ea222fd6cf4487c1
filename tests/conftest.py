"""Shared test settings: deterministic hypothesis, and the embedded spec / a fresh codec.

Kept small and general on purpose; layer-specific fixtures live in the test modules.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

# Same examples on every run and every machine (no example database, no randomness), so a
# failure reproduces and CI cannot turn flaky. AMMR_HYPOTHESIS_PROFILE=explore widens the search.
settings.register_profile("ammr", derandomize=True, database=None, deadline=None, max_examples=100,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", derandomize=False, database=None, deadline=None, max_examples=2000,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("AMMR_HYPOTHESIS_PROFILE", "ammr"))


@pytest.fixture(scope="session")
def spec():
    """The embedded firmware spec (loaded and checked once; immutable)."""
    from ammr.firmware_spec import default_spec

    return default_spec()


@pytest.fixture
def codec(spec):
    """A fresh :class:`~ammr.protocol.codec.Codec` (own alive counters and E2E checkers)."""
    from ammr.protocol.codec import Codec

    return Codec(spec)
