"""The HIL plugin's options: who sends the arm's joint set on a SocketCAN target."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("args, env, expected", [
    ((), {}, "kernel"),                                      # the bridge's own default on SocketCAN
    (("--hil-arm-set", "loop"), {}, "loop"),
    (("--hil-kernel-arm-set",), {"AMMR_HIL_ARM_SET": "loop"}, "kernel"),   # (the older spelling)
    ((), {"AMMR_HIL_ARM_SET": "loop"}, "loop"),
])
def test_who_sends_the_arm_set_on_a_socketcan_target(tmp_path, args, env, expected):
    import os

    (tmp_path / "test_opt.py").write_text(
        "def test_opt(request):\n    print('ARM-SET', request.config.getoption('--hil-arm-set'))\n")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(tmp_path), *args],
                       capture_output=True, text=True, timeout=120, env={**os.environ, **env})
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"ARM-SET {expected}" in r.stdout


def test_an_unknown_arm_set_sender_is_refused_by_name(tmp_path):
    (tmp_path / "test_opt.py").write_text("def test_opt():\n    pass\n")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path),
                        "--hil-arm-set", "bcm"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "--hil-arm-set: invalid choice: 'bcm'" in r.stderr, r.stderr
