"""The README's parallel run (``pytest -n auto``) keeps its two lanes (tests/conftest.py).

A pytest session with two workers over a copy of the suite's conftest and two small files: the
wall-clock tests (``realtime``, ``socketcan``) all run on one worker, in file order, at the nice
value they started with; every lockstep test runs at nice 19; each lockstep file stays on one
worker. Run as a subprocess: it would be the same session otherwise.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("xdist")
# In the real-time lane itself: it starts at the normal nice value, so the lockstep tests' 19 is news.
pytestmark = pytest.mark.realtime

HERE = Path(__file__).resolve().parent

REALTIME = '''
import os, pytest
pytestmark = pytest.mark.realtime

@pytest.mark.parametrize("k", range(4))
def test_rt(k):
    assert os.getpriority(os.PRIO_PROCESS, 0) == int(os.environ["START_NICE"])
'''

SOCKETCAN = '''
import os, pytest

@pytest.mark.socketcan(channels=())
def test_can():
    assert os.getpriority(os.PRIO_PROCESS, 0) == int(os.environ["START_NICE"])
'''

LOCKSTEP = '''
import os, pytest

@pytest.mark.parametrize("k", range({n}))
def test_ls(k):
    assert os.getpriority(os.PRIO_PROCESS, 0) == 19
'''


def test_two_workers_keep_the_real_time_lane_whole_and_the_lockstep_tests_niced(tmp_path):
    d = tmp_path / "tests"
    d.mkdir()
    shutil.copy(HERE / "conftest.py", d / "conftest.py")
    (d / "test_a_lockstep.py").write_text(LOCKSTEP.format(n=6))
    (d / "test_b_realtime.py").write_text(REALTIME)
    (d / "test_c_lockstep.py").write_text(LOCKSTEP.format(n=5))
    (d / "test_d_socketcan.py").write_text(SOCKETCAN)
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    realtime: wall clock\n    socketcan: a kernel\n")
    env = {**os.environ, "AMMR_REQUIRE_SOCKETCAN": "", "START_NICE": str(os.getpriority(os.PRIO_PROCESS, 0))}
    p = subprocess.run([sys.executable, "-m", "pytest", "-n", "2", "-v", "-p", "no:cacheprovider", "tests"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-2000:]
    where = {m.group(2): m.group(1) for m in re.finditer(r"\[(gw\d)\] (?:\[\s*\d+%\] )?PASSED (\S+)", p.stdout)}
    assert len(where) == 6 + 4 + 5 + 1, p.stdout[-3000:]
    rt = {w for t, w in where.items() if "realtime" in t or "socketcan" in t}
    assert len(rt) == 1                                  # the whole real-time lane on one worker
    for f in ("test_a_lockstep", "test_c_lockstep"):
        assert len({w for t, w in where.items() if f in t}) == 1
    # (and each test checked its nice value: the real-time ones as they started, the rest 19)
