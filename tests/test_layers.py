"""The layering of DESIGN.md, enforced: every module's imports (top-level and lazy ones inside
functions) point down the stack, siblings never import each other, and the cores do no I/O.

    firmware_spec -> protocol -> kinematics -> runtime -> {plant_models, bridge} -> hil_tests -> tools

(``ammr.errors``, ``ammr.resources`` and ``ammr.clock`` sit under everything; the clock uses the errors.) A core -- the codecs, the kinematics,
the boards' firmware and the physics, the bridge core and its state, the lockstep runner and its
simulated bus -- is given time and frames and returns frames: it imports no threads, sockets,
subprocesses, queues, python-can, serial ports or wall clocks.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Layer -> rank; a module may import its own layer and any of lower rank.
RANK = {"errors": 0, "clock": 0.5, "firmware_spec": 1, "protocol": 2, "kinematics": 3, "runtime": 4,
        "plant_models": 5, "bridge": 5, "hil_tests": 6, "tools": 7, "__main__": 8}

CORES = ("protocol/*.py", "kinematics/*.py", "plant_models/firmware/*.py", "plant_models/physics/*.py",
         "bridge/core.py", "bridge/state.py", "runtime/lockstep.py", "runtime/bus.py")
IMPURE = {"threading", "socket", "select", "selectors", "subprocess", "asyncio", "queue", "multiprocessing",
          "can", "serial", "time", "signal", "ctypes", "urllib", "http"}
#: Project modules a core may not import either: the loader of files (a core is given its data).
IMPURE_PROJECT = {"ammr.resources"}


def _layer_of_file(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root)
    if rel.parts[0] == "ammr":
        return rel.stem if rel.stem in RANK else "errors"   # ammr/__init__ etc.: the root
    return rel.parts[0]


def imports_of(source: str, module_package: str = "") -> list[tuple[int, str]]:
    """``(line, dotted module)`` of every import in ``source`` (relative ones resolved against
    ``module_package``), wherever it is: lazy imports inside functions count."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module_package.split(".")[: len(module_package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((node.lineno, mod))
    return out


def layer_of_module(name: str) -> str | None:
    """The layer of an ``ammr.*`` module (None for anything outside the project)."""
    parts = name.split(".")
    if parts[0] != "ammr":
        return None
    if len(parts) == 1:
        return "errors"
    return parts[1] if parts[1] in RANK else "errors"


def violations(path_layer: str, source: str, where: str, *, core: bool = False) -> list[str]:
    """What is wrong with one module's imports (empty: nothing)."""
    bad = []
    mine = RANK[path_layer]
    for line, mod in imports_of(source):
        target = layer_of_module(mod)
        if core and (mod in IMPURE_PROJECT or mod.startswith(tuple(m + "." for m in IMPURE_PROJECT))):
            bad.append(f"{where}:{line}: a core imports {mod} (a core reads no files: it is given its data)")
        elif target is not None:
            if target != path_layer and RANK[target] >= mine:
                kind = "sideways" if RANK[target] == mine else "upward"
                bad.append(f"{where}:{line}: {kind} import of {mod} ({path_layer} may import only layers below it)")
        elif core and mod.split(".")[0] in IMPURE:
            bad.append(f"{where}:{line}: a core imports {mod} (no I/O, threads or clocks in a core)")
    return bad


def _project_files(root: Path = ROOT) -> list[Path]:
    files = []
    for layer in RANK:
        d = root / layer
        if d.is_dir():
            files += sorted(d.rglob("*.py"))
    files += sorted((root / "ammr").glob("*.py"))
    return [f for f in files if "__pycache__" not in f.parts and ".venv" not in f.parts]


def _is_core(path: Path, root: Path = ROOT) -> bool:
    rel = path.relative_to(root)
    return any(rel.match(pattern) for pattern in CORES)


def check_tree(root: Path = ROOT) -> tuple[int, list[str]]:
    """``(files checked, violations)`` of the project tree at ``root`` (the layer folders, ammr/)."""
    files = _project_files(root)
    bad = []
    for f in files:
        layer = _layer_of_file(f, root)
        bad += violations(layer, f.read_text(encoding="utf-8"), str(f.relative_to(root)), core=_is_core(f, root))
    return len(files), bad


def test_every_import_points_down_the_layers_and_the_cores_are_pure():
    n, bad = check_tree()
    assert n > 50
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("where, source, expect", [
    ("protocol/evil.py", "from ammr.bridge.core import BridgeCore\n", "protocol/evil.py:1: upward import of ammr.bridge.core"),
    ("bridge/evil.py", "def f():\n    import ammr.plant_models.plant\n", "bridge/evil.py:2: sideways import"),
    ("kinematics/evil.py", "import time\n", "kinematics/evil.py:1: a core imports time"),
    ("plant_models/physics/evil.py", "from socket import socket\n", "a core imports socket"),
    ("plant_models/firmware/evil.py", "from ammr.resources import read_toml\n", "a core imports ammr.resources"),
])
def test_the_checker_flags_a_wrong_module_written_into_a_copy_of_the_tree(tree_copy, where, source, expect):
    # The real check, run over a copy of the project's layer folders with one deliberately wrong
    # module added: it must name that file and line, and only it.
    root, n0 = tree_copy
    bad_file = root / where
    bad_file.write_text(source, encoding="utf-8")
    try:
        n1, found = check_tree(root)
    finally:
        bad_file.unlink()
    assert n1 == n0 + 1
    assert len(found) == 1 and expect in found[0], found


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory):
    """A clean copy of the layer folders (checked clean) and its number of modules."""
    import shutil

    root = tmp_path_factory.mktemp("tree")
    for layer in [*RANK, "ammr"]:
        if (ROOT / layer).is_dir():
            shutil.copytree(ROOT / layer, root / layer,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", "*.o", "build"))
    n0, clean = check_tree(root)
    assert n0 > 50 and clean == []
    return root, n0


# Wire widths come from the spec (a signal's raw range), never from a literal: a modulus of a
# power of two (``% 16``, ``% 256``) or a saturation at 2^n - 1 (``min(x, 255)``) in a core is a
# width someone typed.
_WIDTH_MODULI = {1 << n for n in range(4, 33)}
_WIDTH_CAPS = {(1 << n) - 1 for n in range(4, 33)}


def width_literals(source: str, where: str) -> list[str]:
    bad = []
    for node in ast.walk(ast.parse(source)):
        if (isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mod) and isinstance(node.right, ast.Constant)
                and node.right.value in _WIDTH_MODULI):
            bad.append(f"{where}:{node.lineno}: % {node.right.value} (a signal's width: take it from the spec)")
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("min", "max")
                and any(isinstance(a, ast.Constant) and a.value in _WIDTH_CAPS for a in node.args)):
            bad.append(f"{where}:{node.lineno}: {node.func.id}(..., 2^n - 1) (a signal's maximum: take it from the spec)")
    return bad


def test_no_wire_width_literals_in_the_cores_or_the_scripted_host():
    bad = []
    for f in _project_files():
        if _is_core(f) or f.name == "scripted_host.py":
            bad += width_literals(f.read_text(encoding="utf-8"), str(f.relative_to(ROOT)))
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("source", ["s = (s + 1) % 16\n", "c = min(n, 255)\n", "x = y % 65536\n"])
def test_a_width_literal_is_caught(source):
    assert width_literals(source, "x.py")
    assert not width_literals("s = (s + 1) % self._set_id_modulus\nc = min(n, cap)\nk = i % 3\n", "x.py")


LAYER_FOLDERS = ("firmware_spec", "protocol", "kinematics", "runtime", "plant_models", "bridge", "hil_tests", "tools")


def test_the_readme_lists_the_layers_the_folders_have():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for layer in LAYER_FOLDERS:
        assert (ROOT / layer).is_dir(), layer
        assert f"`{layer}/`" in readme, f"README does not list {layer}/"
    # and the other way round: every top-level package is a layer this test ranks, and setup.py
    # installs exactly these (a new folder is listed, ranked and installed, or it is not a layer)
    packages = {d.name for d in ROOT.iterdir() if (d / "__init__.py").is_file()} - {"ammr"}
    assert packages == set(LAYER_FOLDERS) == {k for k in RANK if (ROOT / k).is_dir()}
    import re

    setup = (ROOT / "setup.py").read_text(encoding="utf-8")
    m = re.search(r"^LAYERS = \((.*?)\)$", setup, re.M)
    assert m and tuple(re.findall(r'"(\w+)"', m.group(1))) == LAYER_FOLDERS, "setup.py LAYERS differs"
    # in the README's order, which is the stack's order, bottom up
    order = [readme.index(f"`{layer}/`") for layer in LAYER_FOLDERS]
    assert order == sorted(order), "the README lists the layers out of the stack's order"


#: What the kinematics stand on (issue 12: "depending only on the robot description and errors").
KINEMATICS_MAY_IMPORT = ("ammr.errors", "ammr.firmware_spec.robot", "ammr.kinematics")


def test_the_kinematics_depend_only_on_the_robot_description_and_the_errors():
    bad = []
    for f in sorted((ROOT / "kinematics").rglob("*.py")):
        for line, mod in imports_of(f.read_text(encoding="utf-8")):
            if layer_of_module(mod) is not None and not any(mod == m or mod.startswith(m + ".")
                                                            for m in KINEMATICS_MAY_IMPORT):
                bad.append(f"{f.relative_to(ROOT)}:{line}: imports {mod}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("layer, source, expect", [
    ("bridge", "from ammr.plant_models.plant import RobotPlant\n", "sideways import of ammr.plant_models.plant"),
    ("kinematics", "def f():\n    from ammr.runtime.realtime import RealtimeRunner\n", "upward import"),
    ("protocol", "import ammr.bridge.core\n", "upward import of ammr.bridge.core"),
    ("runtime", "from ammr.hil_tests.rig import Rig\n", "upward import"),
    ("plant_models", "from ammr.bridge import core\n", "sideways import"),
])
def test_a_wrong_import_is_caught(layer, source, expect):
    found = violations(layer, source, "x.py")
    assert found and expect in found[0], found


@pytest.mark.parametrize("source", ["import threading\n", "import time\n", "from can import Bus\n",
                                    "def f():\n    import socket\n", "import subprocess\n"])
def test_io_in_a_core_is_caught(source):
    assert violations("protocol", source, "x.py", core=True)
    assert not violations("runtime", source, "x.py", core=False)


def test_allowed_imports_pass():
    ok = "from ammr.errors import InputError\nfrom ammr.protocol.codec import Codec\nimport math\n"
    assert not violations("bridge", ok, "x.py", core=True)
    assert not violations("kinematics", "from ammr.firmware_spec.robot import MecanumGeometry\n", "x.py", core=True)


def test_every_shipped_data_file_is_packaged():
    """Every non-Python file in a layer folder (the spec, the C side and its template, the plant's
    data) matches setup.py's package_data, so an installed (non-editable) ``ammr`` reads it with
    ``ammr.resources`` as the checkout does."""
    import fnmatch
    import subprocess

    setup = ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))
    call = next(n for n in ast.walk(setup) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")
    data = ast.literal_eval(next(k.value for k in call.keywords if k.arg == "package_data"))
    tracked = subprocess.run(["git", "ls-files", *LAYER_FOLDERS], cwd=ROOT, capture_output=True, text=True)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout")
    missing = []
    for rel in tracked.stdout.split():
        if rel.endswith(".py"):
            continue
        layer, inner = rel.split("/", 1)
        parts = inner.split("/")   # setuptools globs per path component ("*" never crosses a "/")
        if not any(len(pat.split("/")) == len(parts) and all(map(fnmatch.fnmatchcase, parts, pat.split("/")))
                   for pat in data.get(f"ammr.{layer}", ())):
            missing.append(rel)
    assert not missing, f"not in setup.py package_data: {missing}"
