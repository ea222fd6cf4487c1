"""Make docs/ros/rviz.png: `ammr ros` on the emulated plant, robot_state_publisher and RViz
(Debian's rviz, in Xvfb with Mesa's software GL) showing RobotModel, TF and Odometry on live data.

    apt-get install rviz xvfb        # plus the ROS packages of tests/support_ros.py
    python docs/ros/screenshot.py    # from the checkout, in the project's venv (Pillow writes the PNG)

The graph is tests/support_ros.py's (the one the ROS tests use); the robot drives an arc and the
arm moves to a working pose through a JointTrajectory, then the Xvfb frame buffer is saved.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent / "tests"))

from support_ros import Child, RosGraph  # noqa: E402

from ammr.firmware_spec import default_spec  # noqa: E402
from ammr.kinematics.urdf import arm_joint_names  # noqa: E402


def xwd_to_png(xwd: Path, png: Path) -> None:
    """Xvfb's frame buffer (an XWD file, 24-bit TrueColor in 32-bit pixels) as a PNG (Pillow reads
    no XWD, and Xvfb's -fbdir needs no X client to grab the screen)."""
    import struct

    from PIL import Image

    data = xwd.read_bytes()
    h = struct.unpack(">25I", data[:100])
    header_size, width, height, byte_order, bpp, bytes_per_line, ncolors = h[0], h[4], h[5], h[7], h[11], h[12], h[19]
    if bpp != 32:
        raise SystemExit(f"{xwd}: {bpp} bits per pixel; this reads 32")
    start = header_size + 12 * ncolors
    raw = data[start:start + bytes_per_line * height]
    mode = "BGRX" if byte_order == 0 else "XRGB"     # LSBFirst: B, G, R, pad in memory
    Image.frombuffer("RGB", (width, height), raw, "raw", mode, bytes_per_line, 1).save(png, optimize=True)


def main() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="ammr-rviz-"))
    graph = RosGraph(tmp, {"enable_on_start": True})
    xvfb = rviz = None
    try:
        p = graph.probe
        p.call("wait_connected", topics=["/cmd_vel", "/arm/joint_trajectory"])
        deadline = time.monotonic() + 10
        while graph.plant_control.get("wheel.state") != 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        fb = tmp / "fb"
        fb.mkdir()
        display = ":93"
        xvfb = Child("Xvfb", ["Xvfb", display, "-screen", "0", "1200x760x24", "-fbdir", str(fb), "-nolisten", "tcp"],
                     graph.env)
        time.sleep(1.0)
        env = {**graph.env, "DISPLAY": display, "LIBGL_ALWAYS_SOFTWARE": "1", "QT_X11_NO_MITSHM": "1"}
        rviz = Child("rviz", ["rviz", "-d", str(HERE / "ammr.rviz")], env)
        time.sleep(10.0)                      # RViz on llvmpipe: load the model, subscribe
        # The arm to a working pose (UR's (0, -pi/2, pi/2, -pi/2, -pi/2, 0): the paper's q2 is UR's
        # q2 - pi, docs/kinematics.md), then an arc of the base while /odom leaves its arrows.
        names = arm_joint_names(default_spec().robot)
        p.call("trajectory", names=list(names), points=[([0.5, 1.5708 - 0.35, 1.2, -1.0, -1.5708, 0.0], 2.0)])
        p.call("twist", vx=0.35, vy=0.0, wz=0.35, rate_hz=20, duration_s=5.0, timeout_s=20)
        time.sleep(3.0)
        out = HERE / "rviz.png"
        xwd_to_png(fb / "Xvfb_screen0", out)
        print(f"wrote {out}")
        return 0
    finally:
        for child in (rviz, xvfb):
            if child is not None:
                child.stop()
        graph.close()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
