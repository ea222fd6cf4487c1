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


def _socketcan_required(config) -> bool:
    """A missing SocketCAN is a failure, not a skip: inside the project's kernel (where it must
    work) and where the run asks for it (``AMMR_REQUIRE_SOCKETCAN=1``)."""
    from ammr.tools.kernel import GUEST_MARKER

    return os.environ.get(GUEST_MARKER) == "1" or os.environ.get("AMMR_REQUIRE_SOCKETCAN") == "1"


_SOCKETCAN_STATE: dict[str, str | None] = {}


def socketcan_missing(channel: str = "vcan0") -> str | None:
    """Why the SocketCAN tests cannot run on this kernel (None if AF_CAN and ``channel`` work)."""
    if channel not in _SOCKETCAN_STATE:
        from ammr.tools.kernel import host_has_socketcan

        _SOCKETCAN_STATE[channel] = host_has_socketcan(channel)
    return _SOCKETCAN_STATE[channel]


def pytest_runtest_setup(item):
    """``@pytest.mark.socketcan`` tests need AF_CAN and vcan0: on a kernel without them they skip
    (tests/test_kernel.py runs them in the project's user-mode kernel instead), where SocketCAN is
    required they fail. In a parallel run, a lockstep test runs niced (below)."""
    _nice_if_lockstep(item)
    marker = item.get_closest_marker("socketcan")
    if marker is None:
        return
    for channel in marker.kwargs.get("channels", ("vcan0",)):
        why = socketcan_missing(channel)
        if why is None:
            continue
        if _socketcan_required(item.config):
            pytest.fail(f"SocketCAN is required here and missing: {why}", pytrace=False)
        pytest.skip(f"{why}; tests/test_kernel.py runs the SocketCAN tests in user-mode Linux "
                    "(or: ammr kernel run -- python -m pytest -m socketcan)")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """The counts of the suites run in the kernel (tests/test_kernel.py), from their reports: CI's
    log must show the SocketCAN tests passed, also when a pytest-xdist worker ran them."""
    lines = [line for reports in terminalreporter.stats.values() for r in reports
             if getattr(r, "when", None) == "call"
             for key, value in getattr(r, "user_properties", ()) if key == "ammr_kernel_summary"
             for line in value]
    if lines:
        terminalreporter.section("SocketCAN in the kernel (user-mode Linux)")
        for line in lines:
            terminalreporter.write_line(line)


# -- Parallel runs (pytest-xdist; the README's test command passes -n auto) ---------------------
# Most of the suite is lockstep (simulated time): CPU-bound, indifferent to how it is scheduled.
# The rest runs against the wall clock -- threads, processes, sockets, pseudo-terminals, the
# user-mode kernel -- with statistical margins taken on a machine they had to themselves; beside a
# busy worker they miss them (slcan's plant over a pty at half its rate, an IK stream that never
# started). So in a parallel run the wall-clock tests (``realtime`` or ``socketcan``) are one work
# unit, first in line, run in file order by one worker at normal priority, and every lockstep test
# runs at nice 19: it takes only the CPU the real-time lane leaves. (A worker's lockstep tests come
# after its real-time ones, so a worker never has to lower its nice value again: that needs root.)
# Each other file is a unit of its own, so its module fixtures are set up once, as in a serial run.
REALTIME_GROUP = "realtime"
LOCKSTEP_NICE = 19


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """With ``-n`` and no ``--dist`` of the caller's: xdist's ``loadgroup``, which the lanes are
    made of (before or after xdist's own hook has made it ``load``). Not in addopts: a ``--dist``
    there would break every pytest run where xdist is not installed (a bench's plain pytest)."""
    asked = any(a == "--dist" or a.startswith("--dist=") for a in config.invocation_params.args)
    if getattr(config.option, "numprocesses", None) and getattr(config.option, "dist", None) in ("no", "load") \
            and not asked:
        config.option.dist = "loadgroup"


@pytest.hookimpl(optionalhook=True)     # (an xdist hook: without xdist, never called)
def pytest_configure_node(node):
    """(pytest-xdist, in the controller, per worker) A worker re-reads the command line, not the
    controller's options: tell it the run is ``loadgroup``, so it reports the groups."""
    node.workerinput["ammr_loadgroup"] = node.config.option.dist == "loadgroup"


def pytest_configure(config):
    workerinput = getattr(config, "workerinput", None)
    if workerinput is not None and workerinput.get("ammr_loadgroup"):
        config.option.loadgroup = True


def _realtime(item) -> bool:
    return item.get_closest_marker("realtime") is not None or item.get_closest_marker("socketcan") is not None


def pytest_collection_modifyitems(config, items):
    if not hasattr(config, "workerinput"):      # not a pytest-xdist worker: a serial run, as it was
        return
    realtime = [item for item in items if _realtime(item)]
    lockstep = [item for item in items if not _realtime(item)]
    for item in realtime:
        item.add_marker(pytest.mark.xdist_group(REALTIME_GROUP))
    for item in lockstep:
        item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    items[:] = realtime + lockstep


def _nice_if_lockstep(item) -> None:
    if not hasattr(item.config, "workerinput") or _realtime(item) or not hasattr(os, "setpriority"):
        return
    if os.getpriority(os.PRIO_PROCESS, 0) < LOCKSTEP_NICE:
        os.setpriority(os.PRIO_PROCESS, 0, LOCKSTEP_NICE)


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


@pytest.fixture
def no_leaks():
    """Fail a test that leaves a python-can virtual channel or a thread behind (python-can's own
    suites do the same for virtual channels); leftovers get a 3 s grace period to wind down."""
    import threading
    import time

    import can.interfaces.virtual as can_virtual

    channels_before = set(can_virtual.channels)
    threads_before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 3.0
    while True:
        leaked_ch = set(can_virtual.channels) - channels_before
        leaked_th = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
        if not (leaked_ch or leaked_th) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not leaked_ch, f"virtual channels left open: {sorted(map(str, leaked_ch))}"
    assert not leaked_th, f"threads left running: {[t.name for t in leaked_th]}"


@pytest.fixture
def no_can_environment(monkeypatch):
    """python-can's environment must not leak into a test (tests set it when they need it)."""
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)


@pytest.fixture
def ammr_process():
    """``ammr_process(command, *args)`` -> a running ``python -m ammr`` child (killed after the test)."""
    from support_process import AmmrProcess

    procs: list = []

    def start(command: str, *args: str):
        p = AmmrProcess(command, *args)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.close()


@pytest.fixture
def plant_process(ammr_process):
    """``plant_process(*args)`` -> ``ammr plant *args`` as a child process."""
    return lambda *args: ammr_process("plant", *args)
