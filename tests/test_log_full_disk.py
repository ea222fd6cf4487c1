"""A full disk while recording is an event, not a footnote: the bridge goes on controlling the
robot and says so -- a ``recording_failed`` bridge event, an ``ammr/recorder`` diagnostic at
ERROR, a MAVLink STATUSTEXT and the SYS_STATUS logging bit unhealthy, and ``ammr bridge`` exits
3. Two disks that fill up: a stream that raises ENOSPC after N bytes (in process, any machine),
and a real tmpfs of a few hundred KiB (needs root to mount; skipped otherwise)."""

from __future__ import annotations

import errno
import io
import os
import shutil
import subprocess
import sys
import tempfile
import time

import pytest

from ammr.bridge.runtime import Bridge
from ammr.runtime.canbus import BusConfig
from test_bridge_runtime import Gcs, Plant, start_and_enable, unique_channel, wait_for

pytestmark = pytest.mark.realtime     # wall-clock: one lane of a parallel run (tests/conftest.py)


class FullDisk(io.RawIOBase):
    """A file that accepts ``capacity`` bytes, then raises ENOSPC like a full disk."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.data = bytearray()

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, pos: int, whence: int = 0) -> int:   # only tell() (mcap's writer asks for offsets)
        if (pos, whence) not in ((0, 1), (len(self.data), 0)):
            raise io.UnsupportedOperation("seek")
        return len(self.data)

    def tell(self) -> int:
        return len(self.data)

    def write(self, b) -> int:
        room = self.capacity - len(self.data)
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = min(room, len(b))
        self.data += bytes(b[:n])
        return n


def test_a_full_disk_raises_an_event_a_diagnostic_a_statustext_and_the_logging_bit():
    pytest.importorskip("ammr.bridge.mavlink_io")
    from ammr.bridge.mavlink_link import SENSOR_BITS

    ch = unique_channel("fulldisk")
    events = []
    with Plant(ch):
        bridge = Bridge(BusConfig("virtual", ch))
        # ~2 s of the demo's traffic fit: long enough for SYS_STATUS (1 Hz) to say "healthy" first.
        rec = bridge.record(io.BufferedWriter(FullDisk(200_000)))
        bridge.subscribe("event", events.append)
        link = bridge.add_ground_link("udpin:127.0.0.1:0")
        gcs = Gcs(bridge.ground_transport.local_address[1], link)
        M = gcs.M
        bit = SENSOR_BITS["logging"]
        try:
            with bridge:
                gcs.heartbeat()
                start_and_enable(bridge)
                deadline = time.monotonic() + 20.0
                while time.monotonic() < deadline and not any(e.kind == "recording_failed" for e in events):
                    gcs.heartbeat()
                    bridge.set_twist(0.2, 0.0, 0.0)
                    gcs.pump(0.1)
                assert isinstance(rec.error, OSError) and rec.error.errno == errno.ENOSPC
                before = list(gcs.got)
                n_before = len(gcs.got)
                t_end = time.monotonic() + 2.5            # SYS_STATUS is 1 Hz
                while time.monotonic() < t_end:
                    gcs.heartbeat()
                    bridge.set_twist(0.2, 0.0, 0.0)
                    gcs.pump(0.1)
                after = gcs.got[n_before:]
                # The bridge still controls the robot.
                st = bridge.state()
                assert st.enabled and st.nodes["wheel"].alive and st.base.twist_commanded[0] > 0.1
        finally:
            gcs.close()
    # SYS_STATUS: the logging bit present and healthy while it wrote, unhealthy after (the last
    # one before the failure was seen may already be either).
    ss_before = [m for m in before if m.get_type() == "SYS_STATUS"]
    ss_after = [m for m in after if m.get_type() == "SYS_STATUS"][1:]
    assert ss_before and ss_before[0].onboard_control_sensors_health & bit
    assert ss_after and all(m.onboard_control_sensors_present & bit and m.onboard_control_sensors_enabled & bit
                            and not m.onboard_control_sensors_health & bit for m in ss_after)
    # The bridge event, once; the STATUSTEXT it becomes; the diagnostic.
    failed = [e for e in events if e.kind == "recording_failed"]
    assert len(failed) == 1 and "No space left on device" in failed[0].detail
    texts = [m for m in gcs.got if m.get_type() == "STATUSTEXT" and "log stopped" in m.text]
    assert len(texts) == 1 and texts[0].severity <= M.MAV_SEVERITY_ERROR
    assert "No space left on device" in texts[0].text
    level, name, message, _hw, values = rec.diagnostic_status()
    assert name == "ammr/recorder" and level >= 1 and "No space left on device" in message
    assert dict(values)["error"].startswith("OSError")


def test_no_recording_means_no_logging_bit_and_a_good_one_stays_healthy():
    from ammr.bridge.mavlink_link import SENSOR_BITS

    bit = SENSOR_BITS["logging"]
    ch = unique_channel("fulldisk-none")
    bridge = Bridge(BusConfig("virtual", ch))
    link = bridge.add_ground_link("udpin:127.0.0.1:0")
    try:
        st = bridge.state()
        present, enabled, health = link.sensor_bits(st, 0.0)
        assert not present & bit and not enabled & bit and not health & bit
        bridge2 = Bridge(BusConfig("virtual", unique_channel("fulldisk-ok")))
        bridge2.record(io.BufferedWriter(FullDisk(10**9)))
        link2 = bridge2.add_ground_link("udpin:127.0.0.1:0")
        present, enabled, health = link2.sensor_bits(bridge2.state(), 0.0)
        assert present & bit and enabled & bit and health & bit
        bridge2.stop()
    finally:
        bridge.stop()


def _tmpfs(size: str):
    if shutil.which("mount") is None or os.geteuid() != 0:
        return None
    d = tempfile.mkdtemp(prefix="ammr-tmpfs-")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", d], capture_output=True, text=True)
    if r.returncode != 0:
        os.rmdir(d)
        return None
    return d


def test_ammr_bridge_on_a_full_tmpfs_keeps_running_and_exits_3(tmp_path):
    from ammr.tools.bridge_cmd import EXIT_LOG_FAILED

    d = _tmpfs("160k")
    if d is None:
        pytest.skip("cannot mount a tmpfs here (needs root and mount): the in-process ENOSPC tests cover it")
    plant = subprocess.Popen([sys.executable, "-m", "ammr.tools.cli", "plant", "--serve", "127.0.0.1:0", "--status",
                              "off"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = next(line for line in plant.stdout if "ws://" in line)
        url = url[url.index("ws://"):].split()[0].rstrip("),")
        r = subprocess.run([sys.executable, "-m", "ammr.tools.cli", "bridge", "--interface", "remote", "--channel", url,
                            "--record", f"{d}/session.mcap", "--enable", "--twist", "0.1,0,0", "--duration", "3.5",
                            "--status", "off"], capture_output=True, text=True, timeout=60)
        size = os.path.getsize(f"{d}/session.mcap")
        repaired = subprocess.run([sys.executable, "-m", "ammr.tools.cli", "log", "repair", f"{d}/session.mcap",
                                   "-o", str(tmp_path / "fixed.mcap")], capture_output=True, text=True)
    finally:
        plant.kill()
        plant.wait()
        subprocess.run(["umount", d], check=False)
        os.rmdir(d)
    assert r.returncode == EXIT_LOG_FAILED, (r.returncode, r.stderr[-2000:])
    assert "stopped early" in r.stderr and "No space left on device" in r.stderr
    assert "log stopped" in r.stderr or "session log stopped" in r.stderr
    assert "zero WheelCommand sent" in r.stderr        # the controlled stop still happened
    assert 60_000 < size <= 160 * 1024
    assert repaired.returncode == 0 and "wrote" in repaired.stdout    # what it holds is readable
