"""The soak in CI: a short seeded run of ``ammr.hil_tests.soak`` (lockstep) with every fault kind.

KNOWN_FAILING lists the invariant classes that fire on this branch because their fixes are
another branch's work (issue 13: torn sets, stale commands, event-frame E2E and e-stop release
retries). The lead empties it after merging those: then every class must hold."""

from __future__ import annotations

import pytest

from ammr.hil_tests.soak import INVARIANTS, SoakOptions, run_soak, replay_command
from ammr.errors import InputError
from ammr.tools.cli import main

KNOWN_FAILING: tuple[str, ...] = ()


@pytest.fixture(scope="module")
def report():
    return run_soak(SoakOptions(duration_s=30.0, seed=7, fault_every_s=1.5))


def test_a_short_soak_holds_every_invariant_that_holds_on_this_branch(report):
    assert report.simulated_s >= 30.0
    assert sum(report.faults.values()) >= 10 and sum(report.commands.values()) >= 100
    for k in ("torn_set", "stale_command", "watchdog", "recovery", "memory"):
        assert report.checks.get(k, 0) > 0, f"{k} never checked"
    holding = [k for k in INVARIANTS if k not in KNOWN_FAILING]
    bad = {k: n for k, n in report.counts.items() if k in holding}
    assert not bad, "\n".join(report.lines())


def test_a_violation_names_seed_time_and_a_replay_that_reproduces_it():
    # a spec-breaking plant: the wheel board's watchdog is twice the spec's (a catalogued mutant)
    from ammr.hil_tests.mutants import MUTANTS

    (m,) = [m for m in MUTANTS if m.name == "wheel_watchdog_2x"]
    with m.applied():
        opts = dict(duration_s=15.0, seed=2, kinds=("silence", "drop"), fault_every_s=0.5)
        r = run_soak(SoakOptions(**opts))
        assert r.counts.get("watchdog"), "\n".join(r.lines())
        v = next(v for v in r.violations if v.kind == "watchdog")
        assert "--seed 2" in v.replay and "--stop-at" in v.replay and "--faults silence,drop" in v.replay
        again = run_soak(SoakOptions(**opts, stop_at_s=v.t_s + 0.001))
        assert next(x for x in again.violations if x.kind == "watchdog") == v      # deterministic


def test_the_options_are_checked():
    with pytest.raises(InputError, match="fault kinds"):
        SoakOptions(kinds=("melt",))
    assert replay_command(SoakOptions(duration_s=36.0, seed=2), 1.5).startswith("ammr soak --seed 2 --hours 0.01")


def test_the_cli_runs_a_soak_and_reports(capsys):
    rc = main(["soak", "--hours", "0.002", "--seed", "1", "--faults", "drop,delay",
               "--ignore", ",".join(KNOWN_FAILING)])
    out = capsys.readouterr().out
    assert "soak: seed 1" in out and "watchdog" in out
    assert rc == 0, out


def _soak_with(faults, *, seconds=3.0, seed=11):
    """A soak of ``seconds`` with only ``faults`` (no random ones): the soak and its report."""
    from ammr.hil_tests.soak import _Soak

    s = _Soak(SoakOptions(duration_s=seconds, seed=seed, fault_every_s=1e9), None)
    for f in faults:
        s.injector.add(f)
    return s, s.run()


@pytest.mark.parametrize("delay_s", [0.06, 0.1, 0.146, 0.172, 0.25, 0.31])
def test_a_whole_stream_delayed_beyond_its_timeout_is_the_declared_residual_not_a_violation(delay_s):
    # behaviour.toml [e2e]: a uniformly delayed stream is undetectable without a shared clock. Its
    # held frames keep arriving after the fault ends, interleaved with fresh ones: those are as
    # old as the delay too (the soak takes a held frame's age from the injector, not from the
    # newest payload with the same bytes, which recurs every counter wrap).
    from ammr.plant_models.faults import Fault

    _, r = _soak_with([Fault("delay", "WheelCommand", at_s=1.0, duration_s=0.6, delay_s=delay_s)])
    assert not r.counts.get("stale_command"), "\n".join(r.lines())
    assert r.figures.get("stale_uniform_delay", 0) > 0, "\n".join(r.lines())


def test_a_stale_copy_the_board_obeys_is_judged_by_its_true_age():
    # A board that ignores the alive counter (a catalogued mutant) obeys copies delayed by 163 ms:
    # their payload recurs 150 ms after them, so only the held frame's own send time shows how old
    # it is. Every violation must report that age, not a lower bound of a few ms.
    import re

    from ammr.hil_tests.mutants import by_name
    from ammr.plant_models.faults import Fault

    dup = Fault("duplicate", "WheelCommand", at_s=1.0, duration_s=1.0, copies=1, delay_s=0.163)
    with by_name("board_ignores_alive_counter").applied():
        s, r = _soak_with([dup])
    ages = [float(re.search(r"sent (\d+\.\d+) s earlier", v.detail).group(1))
            for v in r.violations if v.kind == "stale_command"]
    # every copy was obeyed (the mutant takes them all), so every copy is a violation
    assert r.counts.get("stale_command", 0) == s.injector.affected(dup) > 50, "\n".join(r.lines())
    assert ages and all(0.162 <= a <= 0.175 for a in ages), ages
