"""``ammr spec``: the frame table, ``--check`` on the shipped and a broken spec, and error output.

In-process through ``ammr.tools.cli.main([...])`` with capsys, and once as a real subprocess
(``python -m ammr``), as a user or CI runs it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ammr.tools.cli import main
from test_spec import EXPECTED_PROBLEMS, write_broken_copy


def test_spec_prints_the_frame_table_and_bus_load(capsys) -> None:
    assert main(["spec"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() == ["ID", "name", "class", "sender", "period", "rate", "timeout", "DLC", "E2E", "bus"]
    assert set(lines[1]) <= {"-", " "}
    row = next(line for line in lines if line.startswith("0x220"))
    assert row.split() == ["0x220", "WheelCommand", "command", "host", "10", "ms", "100", "Hz", "50", "ms", "8",
                           "0x0B70", "can0"]
    assert next(line for line in lines if line.startswith("0x000")).split()[:5] == ["0x000", "EStop", "emergency",
                                                                                  "host", "event"]
    assert sum(1 for line in lines if line.startswith("0x")) == 29
    assert "bus can0 (1000 kbit/s" in out and "2197 frames/s" in out
    assert "24.4% nominal" in out and "29.7% worst case" in out and "budget 60%" in out


def test_check_passes_on_the_shipped_spec(capsys) -> None:
    assert main(["spec", "--check"]) == 0
    cap = capsys.readouterr()
    assert cap.out.startswith("spec OK: 29 frames, 4 nodes; can0: 29.7% worst case")
    assert cap.err == ""


def test_check_fails_listing_every_problem(tmp_path: Path, capsys) -> None:
    dbc, behaviour = write_broken_copy(tmp_path)
    assert main(["spec", "--check", "--dbc", str(dbc), "--behaviour", str(behaviour)]) == 1
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.splitlines()
    n = sum(1 for line in lines if line.startswith("  - "))
    assert lines[0] == f"{n} problems in the spec:" and n >= len(EXPECTED_PROBLEMS)
    for want in EXPECTED_PROBLEMS:
        assert any(line.startswith("  - ") and want in line for line in lines), want


def test_table_of_a_broken_spec_points_to_check(tmp_path: Path, capsys) -> None:
    dbc, behaviour = write_broken_copy(tmp_path)
    assert main(["spec", "--dbc", str(dbc), "--behaviour", str(behaviour)]) == 0
    cap = capsys.readouterr()
    assert "WheelSpeeds" in cap.out and "run `ammr spec --check` for the list" in cap.err


def test_generate_refuses_a_broken_spec(tmp_path: Path, capsys) -> None:
    # Refused before anything is written (so this test cannot touch the source tree).
    dbc, behaviour = write_broken_copy(tmp_path)
    assert main(["spec", "--generate", "--dbc", str(dbc), "--behaviour", str(behaviour)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "problems in the firmware spec" in err


@pytest.mark.parametrize("args, message", [
    (["spec", "--dbc", "/nonexistent/ammr.dbc"], "error: cannot read /nonexistent/ammr.dbc"),
    (["spec", "--check", "--behaviour", "/nonexistent/b.toml"], "error: cannot read /nonexistent/b.toml"),
])
def test_errors_print_one_line_and_exit_1(capsys, args, message) -> None:
    assert main(args) == 1
    cap = capsys.readouterr()
    assert cap.err.startswith(message) and len(cap.err.strip().splitlines()) == 1
    assert "Traceback" not in cap.err


def test_config_error_names_file_key_and_value(tmp_path: Path, capsys) -> None:
    from test_spec import write_behaviour

    p = write_behaviour(tmp_path, "buses.can0", "bitrate = 1_000_000", "bitrate = 1.5")
    assert main(["spec", "--check", "--behaviour", str(p)]) == 1
    assert capsys.readouterr().err == f"error: {p}: buses.can0.bitrate = 1.5: must be an integer\n"


def test_debug_shows_the_traceback() -> None:
    from ammr.errors import ConfigError

    with pytest.raises(ConfigError):
        main(["--debug", "spec", "--dbc", "/nonexistent/ammr.dbc"])


def test_usage_errors_exit_2(capsys) -> None:
    with pytest.raises(SystemExit) as ei:
        main(["spec", "--check", "--generate"])
    assert ei.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_subprocess_python_m_ammr(tmp_path: Path) -> None:
    ok = subprocess.run([sys.executable, "-m", "ammr", "spec", "--check"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.startswith("spec OK:")
    dbc, behaviour = write_broken_copy(tmp_path)
    bad = subprocess.run([sys.executable, "-m", "ammr", "spec", "--check", "--dbc", str(dbc), "--behaviour",
                          str(behaviour)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1
    for want in EXPECTED_PROBLEMS:
        assert want in bad.stderr


# -- --check covers the generated files ------------------------------------------------------

def generated_copy(tmp_path: Path) -> Path:
    """A copy of every generated file (and nothing else) under ``tmp_path``: a tree to tamper."""
    from ammr.firmware_spec import default_spec
    from ammr.tools.codegen import generated_files, repo_root

    root = tmp_path / "tree"
    for rel in generated_files(default_spec()):
        dst = root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes((repo_root() / rel).read_bytes())
    return root


def _generated() -> list[str]:
    from ammr.firmware_spec import default_spec
    from ammr.tools.codegen import generated_files

    return sorted(generated_files(default_spec()))


def test_check_passes_on_a_fresh_copy_of_the_generated_files(tmp_path: Path, capsys) -> None:
    root = generated_copy(tmp_path)
    assert main(["spec", "--check", "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("spec OK:") and f"{len(_generated())} generated files up to date" in out


@pytest.mark.parametrize("rel", _generated())
@pytest.mark.parametrize("how", ["edited", "missing"])
def test_check_fails_on_an_edited_or_missing_generated_file(tmp_path: Path, capsys, rel: str, how: str) -> None:
    root = generated_copy(tmp_path)
    p = root / rel
    if how == "missing":
        p.unlink()
    else:  # one character changed in the middle of the file
        text = p.read_text(encoding="utf-8")
        i = len(text) // 2
        p.write_text(text[:i] + ("X" if text[i] != "X" else "Y") + text[i + 1:], encoding="utf-8")
    assert main(["spec", "--check", "--root", str(root)]) == 1
    cap = capsys.readouterr()
    assert cap.out == ""
    assert cap.err.startswith("1 problem in the spec:") and f"  - {rel}" in cap.err
    if how == "missing":
        assert f"{rel} is missing" in cap.err
    else:
        line = text[:i].count("\n") + 1
        assert f"{rel} is stale or edited: line {line} differs from what `ammr spec --generate` writes" in cap.err
    assert "run `ammr spec --generate`" in cap.err


def test_check_of_the_installed_tree_sees_a_tampered_file(tmp_path: Path, capsys, monkeypatch) -> None:
    """The issue's case without --root: firmware_spec/c/ammr.c tampered in the tree ammr runs
    from (here a copy, as the test must not touch the checkout)."""
    root = generated_copy(tmp_path)
    c = root / "firmware_spec/c/ammr.c"
    c.write_text(c.read_text(encoding="utf-8").replace("round(value / 0.01)", "(value / 0.01)", 1), encoding="utf-8")
    monkeypatch.setattr("ammr.tools.codegen.repo_root", lambda: root)
    assert main(["spec", "--check"]) == 1
    err = capsys.readouterr().err
    assert "firmware_spec/c/ammr.c is stale or edited" in err and "spec OK" not in err


def test_subprocess_check_of_a_tampered_tree(tmp_path: Path) -> None:
    root = generated_copy(tmp_path)
    m = root / "protocol/messages.py"
    m.write_text(m.read_text(encoding="utf-8") + "# hand edit\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "ammr", "spec", "--check", "--root", str(root)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "protocol/messages.py is stale or edited" in proc.stderr, proc.stderr
