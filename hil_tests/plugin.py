"""pytest plugin of the HIL suites: picks the target the suites run against.

``--hil-target`` (or ``AMMR_HIL_TARGET``):

- ``lockstep`` (default): the emulated plant on simulated buses, simulated clock. CI runs this.
- ``virtual``: the emulated plant in-process on python-can's ``virtual`` interface, real time.
- ``INTERFACE:CHANNEL`` (e.g. ``socketcan:can0``, ``remote:ws://127.0.0.1:54701/``): the
  bridge alone on that python-can bus, against real boards on the bench. Suites that need ground
  truth or fault injection skip there, saying why. With ``--hil-plant process`` each test starts
  ``ammr plant`` on that bus as a separate process (``socketcan:vcan0`` in the project's kernel:
  two processes on a real kernel, as on the robot) and reads truth / injects faults through the
  plant's control channel.

Markers: ``truth`` (needs the plant's ground truth), ``faults`` (needs fault injection),
``lockstep_only`` (relies on simulated time).

``AMMR_MUTANT=name`` applies one defect of :mod:`ammr.hil_tests.mutants` for the whole session
(what ``ammr mutants`` does, one process per mutant).

Deadlines: every HIL test gets ``--hil-timeout`` seconds of wall time (default 120, or
``AMMR_HIL_TIMEOUT``; 0 = none) through pytest-timeout, unless it carries its own
``@pytest.mark.timeout``: a broken target (a board that never answers, a bridge that never
declares it lost) fails the test instead of hanging the suite. Without pytest-timeout installed
the deadline is not enforced and the run says so.

Loaded through the ``pytest11`` entry point, so ``pytest --pyargs ammr.hil_tests`` works from an
installed package on the bench.
"""

from __future__ import annotations

import os

import pytest

from ammr.hil_tests.rig import LockstepRig, Rig


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("ammr-hil")
    group.addoption("--hil-target", default=os.environ.get("AMMR_HIL_TARGET", "lockstep"),
                    help="lockstep (default), virtual, or INTERFACE:CHANNEL of a python-can bus with real boards")
    group.addoption("--hil-plant", default=os.environ.get("AMMR_HIL_PLANT", "none"), choices=("none", "process"),
                    help="with an INTERFACE:CHANNEL target: 'none' (default: real boards on the bus) or 'process' "
                         "(start `ammr plant` on that bus for each test; ground truth and faults through its "
                         "control channel)")
    group.addoption("--hil-arm-set", choices=("kernel", "loop"), default=os.environ.get("AMMR_HIL_ARM_SET", "kernel"),
                    help="on a SocketCAN target, who sends the arm's joint set: 'kernel' (default: the broadcast "
                         "manager, as the bridge does on the robot) or 'loop' (the bridge's loop, "
                         "Bridge(kernel_arm_set=False))")
    group.addoption("--hil-kernel-arm-set", action="store_const", const="kernel", dest="hil_arm_set",
                    help="the same as --hil-arm-set kernel (the default now)")
    group.addoption("--hil-timeout", type=float, default=float(os.environ.get("AMMR_HIL_TIMEOUT", "120")),
                    help="wall-clock deadline of each HIL test in seconds (pytest-timeout; 0 = none; default 120)")


def _check_target(target: str) -> None:
    if target in ("lockstep", "virtual"):
        return
    interface, sep, channel = target.partition(":")
    if not sep or not interface or not channel:
        raise pytest.UsageError(f"--hil-target {target!r}: use lockstep, virtual or INTERFACE:CHANNEL "
                                "(e.g. socketcan:can0)")


def pytest_configure(config: pytest.Config) -> None:
    _check_target(config.getoption("--hil-target"))
    mutant = os.environ.get("AMMR_MUTANT")
    if mutant:
        # `ammr mutants`: one deliberate defect (hil_tests/mutants.py) for this whole session.
        from ammr.hil_tests.mutants import by_name

        cm = by_name(mutant).applied()
        cm.__enter__()

        def undo() -> None:
            cm.__exit__(None, None, None)

        config.add_cleanup(undo)
    for line in ("truth: needs the emulated plant's ground truth",
                 "faults: needs fault injection (emulated plant)",
                 "lockstep_only: relies on the simulated clock",
                 "realtime: runs against the wall clock (the project's parallel runs give these one lane)"):
        config.addinivalue_line("markers", line)


def _is_hil_test(item: pytest.Item) -> bool:
    mod = getattr(item, "module", None)
    return mod is not None and (mod.__name__.startswith("ammr.hil_tests.") or mod.__name__.startswith("hil_tests."))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    deadline = config.getoption("--hil-timeout")
    if not deadline or deadline <= 0:
        return
    if not config.pluginmanager.hasplugin("timeout"):
        if any(_is_hil_test(i) for i in items):
            config.issue_config_time_warning(pytest.PytestConfigWarning(
                "pytest-timeout is not installed: the HIL tests run without a deadline (pip install pytest-timeout)"),
                stacklevel=2)
        return
    for item in items:
        if _is_hil_test(item) and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(deadline))


def make_rig(target: str, plant: str = "none", kernel_arm_set: bool = True, **kwargs) -> Rig:
    if target == "lockstep":
        return LockstepRig(**kwargs)
    from ammr.hil_tests.realtime_rig import RealtimeRig

    if target == "virtual":
        return RealtimeRig.with_plant(**kwargs)
    _check_target(target)
    interface, _, channel = target.partition(":")
    kwargs.pop("plant_kwargs", None)    # a plant in another process has its own defaults
    return RealtimeRig.on_bus(interface, channel, plant=None if plant == "none" else plant,
                              kernel_arm_set=kernel_arm_set, **kwargs)


@pytest.fixture
def hil_target(request: pytest.FixtureRequest) -> str:
    return request.config.getoption("--hil-target")


@pytest.fixture
def rig_factory(request: pytest.FixtureRequest, hil_target: str):
    """``rig_factory(**kwargs)`` -> a started-to-boot Rig for the chosen target (closed after the test)."""
    made: list[Rig] = []

    def factory(**kwargs) -> Rig:
        node = request.node
        if node.get_closest_marker("lockstep_only") and hil_target != "lockstep":
            pytest.skip(f"relies on the simulated clock; target is {hil_target}")
        r = make_rig(hil_target, request.config.getoption("--hil-plant"),
                     kernel_arm_set=request.config.getoption("--hil-arm-set") == "kernel", **kwargs)
        if node.get_closest_marker("truth") and not r.has_truth:
            r.close()
            pytest.skip(f"needs the plant's ground truth; target {hil_target} has real boards")
        if node.get_closest_marker("faults") and not r.has_faults:
            r.close()
            pytest.skip(f"needs fault injection; target {hil_target} has none")
        made.append(r)
        return r

    yield factory
    for r in made:
        r.close()


@pytest.fixture
def rig(rig_factory) -> Rig:
    """A rig for the chosen target, boards booted and enabled."""
    r = rig_factory()
    r.start()
    return r
