"""``ammr kernel``: run a command on a real Linux kernel with SocketCAN (user-mode Linux).

``ammr kernel run -- CMD ...`` boots Debian's user-mode Linux with this machine's filesystem
as root, loads the CAN modules, brings up ``vcan0`` and ``vcan1`` (``--vcan`` to choose),
runs ``CMD`` in the current folder with the current environment, and exits with its status.
``ammr kernel check`` says what is installed. See :mod:`ammr.tools.kernel`.
"""

from __future__ import annotations

import argparse
import sys

from ammr.tools._args import positive_float


def add_subparser(sub) -> None:
    p = sub.add_parser("kernel", help="run a command on a real kernel with SocketCAN and vcan (user-mode Linux)",
                       description="Run a command inside user-mode Linux with the CAN stack and vcan interfaces, "
                                   "for machines whose kernel has no AF_CAN (containers, CI, WSL, macOS hosts "
                                   "with a Linux VM without vcan).")
    ksub = p.add_subparsers(dest="kernel_command", metavar="ACTION")
    ksub.required = True
    r = ksub.add_parser("run", help="boot the kernel and run CMD in it (exit status: CMD's)",
                        description="Boot user-mode Linux and run CMD (after --) in the current folder with the "
                                    "current environment; vcan interfaces are up and the CAN modules (can, can-raw, "
                                    "can-bcm, can-gw, can-dev, vcan, vxcan, slcan) loaded.")
    r.add_argument("--vcan", default="vcan0,vcan1", metavar="IF[,IF...]",
                   help="vcan interfaces to create (default vcan0,vcan1; '' for none)")
    r.add_argument("--mem", default="1536M", help="the kernel's memory (default 1536M)")
    r.add_argument("--timeout", type=positive_float, default=None, metavar="S",
                   help="kill the kernel after S seconds (an error)")
    r.add_argument("--kernel", default=None, metavar="PATH", help="the UML binary (default: linux.uml, or $AMMR_UML)")
    r.add_argument("--keep", action="store_true", help="keep the run folder (init script, console log)")
    r.add_argument("--rt", type=int, default=None, metavar="PRIO",
                   help="run the kernel under SCHED_FIFO at priority PRIO (1-99; needs root or CAP_SYS_NICE): "
                        "its one virtual CPU is not stalled by other work on the host (real-time tests on a "
                        "busy machine)")
    r.add_argument("cmd", nargs=argparse.REMAINDER, metavar="-- CMD", help="the command and its arguments")
    r.set_defaults(func=run)
    c = ksub.add_parser("check", help="say whether the kernel and its CAN modules are installed")
    c.add_argument("--kernel", default=None, metavar="PATH")
    c.set_defaults(func=check)


def run(args: argparse.Namespace) -> int:
    from ammr.errors import InputError
    from ammr.tools.kernel import last_rt_priority, run_in_kernel

    cmd = list(args.cmd)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if not cmd:
        raise InputError("ammr kernel run: no command given (ammr kernel run -- CMD ARGS...)", field="cmd", value=cmd)
    vcan = [v.strip() for v in args.vcan.split(",") if v.strip()]
    rc = run_in_kernel(cmd, vcan=vcan, mem=args.mem, timeout_s=args.timeout, kernel=args.kernel,
                       keep_run_dir=args.keep, rt_priority=args.rt)
    if args.rt is not None and last_rt_priority() is None:
        print(f"ammr kernel: SCHED_FIFO {args.rt} was refused (needs root or CAP_SYS_NICE); "
              "the kernel ran with normal scheduling", file=sys.stderr)
    return rc


def check(args: argparse.Namespace) -> int:
    from ammr.tools.kernel import find_kernel, host_has_socketcan

    host = host_has_socketcan(None)
    print(f"host kernel: {'AF_CAN available' if host is None else host}")
    info = find_kernel(args.kernel)
    print(info.describe())
    return 0 if not info.missing_modules else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(1)
