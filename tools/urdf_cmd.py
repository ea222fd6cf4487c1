"""``ammr urdf``: print the robot's URDF, generated from the spec (robot.toml's geometry,
behaviour.toml's joint velocity limits) by :func:`ammr.kinematics.urdf.spec_urdf`.

Examples::

    ammr urdf > ammr.urdf                       # the embedded default robot
    ammr urdf --config my_robot/ -o my_robot.urdf
    check_urdf <(ammr urdf)                     # ROS's liburdfdom-tools, if installed
"""

from __future__ import annotations

import argparse
import sys

from ammr.tools.spec_cmd import add_spec_arguments


def add_subparser(sub) -> None:
    p = sub.add_parser("urdf", help="print the robot's URDF (generated from the spec)",
                       description="Print the URDF of the robot described by the spec: base_link with the chassis "
                                   "and the four mecanum wheels, the arm at its mount with its DH joints, the tool "
                                   "frame, the IMU and dose-sensor frames. The ROS node publishes the same text as "
                                   "/robot_description.")
    add_spec_arguments(p)
    p.add_argument("--config", metavar="DIR",
                   help="folder with the spec files (robot.toml, behaviour.toml, *.dbc); --robot/--behaviour/--dbc "
                        "override")
    p.add_argument("-o", "--output", metavar="FILE", help="write the URDF to FILE instead of stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ammr.errors import ConfigError
    from ammr.firmware_spec import load_spec
    from ammr.kinematics.urdf import spec_urdf
    from ammr.tools.plant_cmd import spec_files

    files = spec_files(args)
    spec = load_spec(files["dbc"], files["behaviour"], files["robot"])
    text = spec_urdf(spec)
    if args.output:
        try:
            with open(args.output, "w", encoding="utf-8") as f:
                f.write(text)
        except OSError as exc:
            raise ConfigError(f"--output {args.output}: cannot write: {exc.strerror or exc}", field="output",
                              value=args.output) from None
    else:
        sys.stdout.write(text)
    return 0
