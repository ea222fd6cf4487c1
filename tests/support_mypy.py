"""mypy over the ``ammr.*`` namespace.

mypy cannot see the namespace through the editable install: setuptools maps ``ammr.protocol``
onto the top-level folder ``protocol/`` with an import hook, which mypy (reading files, not
importing) does not run, and no ``mypy_path`` makes ``protocol/`` look like ``ammr/protocol``.
So :func:`build_shim` lays the namespace out as it is installed -- a folder ``ammr/`` holding
symlinks to ``ammr/*.py`` and to each layer folder -- and mypy reads the real files through it
(``mypy_path`` = the shim, ``explicit_package_bases``; the rest of the configuration is
``[tool.mypy]`` in pyproject.toml).

    python tests/support_mypy.py            # the checked targets (CHECKED)
    python tests/support_mypy.py -p ammr.bridge   # anything else in the namespace
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ("firmware_spec", "protocol", "kinematics", "runtime", "plant_models", "bridge", "hil_tests", "tools")

#: What CI type-checks: the cores (DESIGN.md: pure, given time and frames), the fault injector,
#: the clock and the loaders under everything, the spec loader, the tools, and every bridge
#: module but two. Other modules are read for their types (follow_imports = silent) but their own
#: errors are not reported yet (``-p ammr``: 73 in 11 modules on 2026-12-17, runtime/ and the
#: HIL rigs most of them).
BRIDGE_CHECKED = ("core", "diagnostics", "log_convert", "log_play", "mavlink_io", "mavlink_link", "mcap_writer",
                  "recorder", "ros1_node", "ros2_schemas", "ros_interface", "state", "survey")
CHECKED = ("-p", "ammr.protocol", "-p", "ammr.kinematics", "-p", "ammr.plant_models.firmware",
           "-p", "ammr.plant_models.physics", "-p", "ammr.plant_models.faults", "-m", "ammr.plant_models.plant",
           "-m", "ammr.runtime.lockstep", "-m", "ammr.runtime.bus",
           "-m", "ammr.clock", "-m", "ammr.errors", "-m", "ammr.resources", "-p", "ammr.firmware_spec", "-p", "ammr.tools",
           *(a for m in BRIDGE_CHECKED for a in ("-m", f"ammr.bridge.{m}")))


def build_shim(dest: Path) -> Path:
    """``dest/ammr``: the installed layout of the namespace, as symlinks into the worktree."""
    ns = dest / "ammr"
    ns.mkdir(parents=True, exist_ok=True)
    for f in sorted((ROOT / "ammr").glob("*.py")):
        link = ns / f.name
        if not link.exists():
            link.symlink_to(f)
    for layer in LAYERS:
        link = ns / layer
        if not link.exists():
            link.symlink_to(ROOT / layer, target_is_directory=True)
    return dest


def run_mypy(args: tuple[str, ...] | list[str] = CHECKED, *, shim: Path | None = None,
             cache_dir: Path | None = None) -> subprocess.CompletedProcess[str]:
    shim = build_shim(shim if shim is not None else ROOT / ".mypy_shim")
    env = dict(os.environ, MYPYPATH=str(shim))
    cmd = [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml")]
    if cache_dir is not None:
        cmd += ["--cache-dir", str(cache_dir)]
    # Run from the shim: mypy names files by the path it found them under (ammr/protocol/codec.py).
    return subprocess.run(cmd + list(args), cwd=shim, env=env, capture_output=True, text=True)


if __name__ == "__main__":
    proc = run_mypy(sys.argv[1:] or CHECKED)
    sys.stdout.write(proc.stdout)
    sys.stderr.write(proc.stderr)
    sys.exit(proc.returncode)
