"""One loader of "a user's file or the shipped one" (ammr.resources): every data loader (the
spec's TOML, the DBC, the radiation field, the fault scenarios) goes through it and reports a bad
file the same way."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from ammr.errors import AmmrError, ConfigError
from ammr.resources import read_resource, read_toml, resource_file, shipped_names

ROOT = Path(__file__).resolve().parent.parent


def _spec_toml(p):
    from ammr.firmware_spec import load_toml

    return load_toml(p, "behaviour.toml")


def _field(p):
    from ammr.plant_models.plant import load_field

    return load_field(p)


def _scenario(p):
    from ammr.plant_models.faults import load_scenario

    return load_scenario(p)


LOADERS = [_spec_toml, _field, _scenario]


@pytest.mark.parametrize("load", LOADERS)
@pytest.mark.parametrize("content, message", [
    (b"a = 1\nb = \xb0\n", "not UTF-8 (TOML files are UTF-8): byte 0xB0 at line 2, column 5"),
    (b"[[x]\n", "not valid TOML"),
])
def test_every_loader_reports_a_bad_file_the_same_way(tmp_path, load, content, message):
    p = tmp_path / "bad.toml"
    p.write_bytes(content)
    with pytest.raises(ConfigError) as ei:
        load(p)
    assert str(ei.value).startswith(f"{p}: {message}"), str(ei.value)
    assert ei.value.field == "path" and isinstance(ei.value, AmmrError)


def test_shipped_and_user_files_read_alike(tmp_path):
    data, source = read_resource(None, "ammr.firmware_spec", "behaviour.toml")
    assert source == "<embedded behaviour.toml>" and data
    copy = tmp_path / "behaviour.toml"
    copy.write_bytes(data)
    assert read_toml(copy, "ammr.firmware_spec", "behaviour.toml") == (
        read_toml(None, "ammr.firmware_spec", "behaviour.toml")[0], str(copy))
    with resource_file(None, "ammr.firmware_spec", "ammr.dbc") as p:
        assert p.is_file() and p.read_bytes()[:7] == b"VERSION"
    with pytest.raises(ConfigError, match=r"cannot read radiation field .*nope\.toml"):
        read_resource(tmp_path / "nope.toml", "ammr.plant_models", what="radiation field")
    assert {"watchdog", "brownout"} <= set(shipped_names("ammr.plant_models", "data/scenarios", ".toml"))


def test_no_other_module_reads_package_resources_itself():
    # The loader is written once: importlib.resources appears in ammr/resources.py only.
    offenders = []
    for layer in ("ammr", "firmware_spec", "protocol", "kinematics", "runtime", "plant_models", "bridge",
                  "hil_tests", "tools"):
        for f in sorted((ROOT / layer).rglob("*.py")):
            if f == ROOT / "ammr" / "resources.py" or "__pycache__" in f.parts:
                continue
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                names += ([f"{node.module}.{a.name}" for a in node.names]
                          if isinstance(node, ast.ImportFrom) and node.module else [])
                if any(n.startswith("importlib.resources") for n in names):
                    offenders.append(f"{f.relative_to(ROOT)}:{node.lineno}")
    assert not offenders, offenders
