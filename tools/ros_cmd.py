"""``ammr ros``: the bridge as a ROS 1 node (rospy), on a CAN bus (python-can) in real time.

Examples::

    ammr ros --interface socketcan --channel can0                      # on the robot
    ammr ros -i remote -c ws://127.0.0.1:54701/ _enable_on_start:=true # against `ammr plant --serve`
    ammr ros -i socketcan -c can0 cmd_vel:=/nav/cmd_vel __name:=base    # ROS remappings

The node (:mod:`ammr.bridge.ros1_node`) is the same bridge as ``ammr bridge`` (core, transports,
safety, ``--record``, ``--mavlink``) with ROS as one more command source and state sink. Bus and
spec options may also come from the node's private parameters (``~interface``, ``~channel``,
``~bitrate``, ``~config``); the options here win. Needs rospy: a Python that sees Debian's
``python3-rospy`` and the message packages (README "ROS").
"""

from __future__ import annotations

import argparse
import sys

from ammr.tools._args import positive_int as _positive_int
from ammr.tools.spec_cmd import add_spec_arguments


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "ros", help="run the bridge as a ROS 1 node (rospy) until Ctrl-C",
        description="Run the bridge as a ROS 1 node: /cmd_vel, arm/joint_trajectory and arm/target_pose in; /odom, "
                    "/tf, /joint_states, /imu, /dose_rate and /diagnostics out; /robot_description; services "
                    "~enable, ~disable, ~estop, ~release_estop, ~clear_faults, ~set_enabled. ROS_MASTER_URI names "
                    "the master. Interface, channel and bitrate follow python-can's conventions.")
    bus = p.add_argument_group("bus (python-can; or the parameters ~interface, ~channel, ~bitrate)")
    bus.add_argument("-i", "--interface", metavar="NAME", help="python-can interface: socketcan, slcan, remote, ...")
    bus.add_argument("-c", "--channel", metavar="CH", action="append",
                     help="channel of each host bus, in the spec's order: 'can0', or 'can0,can1'")
    bus.add_argument("-b", "--bitrate", metavar="BIT/S", type=_positive_int, help="bitrate passed to the interface")
    bus.add_argument("--can-config", metavar="FILE", help="python-can config file to read instead of the default ones")
    bus.add_argument("--can-context", metavar="SECTION", help="section of the python-can config file")
    bus.add_argument("--bus-option", metavar="KEY=VALUE", action="append", default=[],
                     help="extra keyword argument for the interface (repeatable)")
    add_spec_arguments(p)
    p.add_argument("--config", metavar="DIR", help="folder with the spec files (or the parameter ~config)")
    p.add_argument("--record", metavar="FILE.mcap", help="also log the session to an MCAP file (as ammr bridge)")
    p.add_argument("--mavlink", metavar="ADDRESS", help="also serve the MAVLink ground-station link (as ammr bridge)")
    p.add_argument("ros_args", nargs="*", metavar="NAME:=VALUE",
                   help="ROS arguments: remappings (cmd_vel:=/nav/cmd_vel), private parameters (_odom_rate_hz:=20), "
                        "__name:=, __ns:= (roslaunch adds its own)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from ammr.errors import ConfigError

    try:
        from ammr.bridge import ros1_node
    except ImportError as exc:
        raise ConfigError(f"ammr ros needs rospy and the ROS 1 message packages, which this Python ({sys.executable}, "
                          f"{sys.version.split()[0]}) cannot import ({exc}). On Debian: apt-get install "
                          "python3-rospy python3-geometry-msgs python3-nav-msgs python3-sensor-msgs "
                          "python3-trajectory-msgs python3-tf2-msgs python3-diagnostic-msgs python3-std-srvs, then run "
                          "ammr from a venv made with /usr/bin/python3 -m venv --system-site-packages (README 'ROS')",
                          field="rospy", value=str(exc)) from None
    bad = [a for a in args.ros_args if ":=" not in a]
    if bad:
        raise ConfigError(f"unexpected argument(s) {' '.join(bad)}: ROS arguments are NAME:=VALUE", field="ros_args",
                          value=bad)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO if args.debug else logging.WARNING, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")
    ros1_node.init(args.ros_args)
    return ros1_node.run_node(lambda get_param: _make_bridge(args, get_param))


def _make_bridge(args: argparse.Namespace, get_param):
    from ammr.bridge.runtime import Bridge
    from ammr.errors import ConfigError
    from ammr.firmware_spec import load_spec
    from ammr.tools.bridge_cmd import host_bus_configs
    from ammr.tools.plant_cmd import spec_files

    # the options win over the node's private parameters
    args.interface = args.interface or get_param("interface", None)
    if not args.channel and get_param("channel", None):
        args.channel = [str(get_param("channel", None))]
    args.bitrate = args.bitrate or get_param("bitrate", None)
    args.config = args.config or get_param("config", None)
    files = spec_files(args)
    spec = load_spec(files["dbc"], files["behaviour"], files["robot"])
    bridge = Bridge(host_bus_configs(args, spec), spec=spec, name="ros")
    if args.mavlink:
        bridge.add_ground_link(args.mavlink)
    if args.record:
        try:
            bridge.record(args.record)
        except OSError as exc:
            raise ConfigError(f"--record {args.record}: cannot write: {exc.strerror or exc}", field="record",
                              value=args.record) from None
    return bridge
