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
