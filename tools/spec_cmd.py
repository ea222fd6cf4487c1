"""``ammr spec``: print the frame table and bus load; ``--check`` validates the spec and the
generated files; ``--generate`` writes the generated files."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_spec_arguments(parser: argparse.ArgumentParser) -> None:
    """--dbc/--behaviour/--robot: the spec files (embedded defaults when not given)."""
    g = parser.add_argument_group("spec files (default: the embedded spec)")
    g.add_argument("--dbc", metavar="PATH", help="DBC file with the frames and signals")
    g.add_argument("--behaviour", metavar="PATH", help="behaviour TOML (rates, timeouts, limits, faults)")
    g.add_argument("--robot", metavar="PATH", help="robot TOML (geometry)")


def add_subparser(sub) -> None:
    p = sub.add_parser("spec", help="show, check or generate code from the firmware spec",
                       description="Print the frame table and the bus load of the firmware spec.")
    add_spec_arguments(p)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true",
                      help="validate the spec and the generated files (Python messages, C sources, golden vectors) "
                           "against it; list every problem, exit 1 if any")
    mode.add_argument("--generate", action="store_true",
                      help="write the generated Python messages and C sources into the source tree")
    p.add_argument("--root", metavar="DIR", type=Path,
                   help="the source tree whose generated files --check compares and --generate writes "
                        "(default: the checkout ammr runs from)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ammr.firmware_spec import check_spec, load_spec

    spec = load_spec(args.dbc, args.behaviour, args.robot, check=False)
    problems = check_spec(spec)
    if args.check:
        if not problems:  # generating from a spec with problems is refused: nothing to compare then
            from ammr.tools.codegen import check_generated, generated_files

            problems = check_generated(spec, args.root)
        if problems:
            print(f"{len(problems)} problem{'s' if len(problems) != 1 else ''} in the spec:", file=sys.stderr)
            for p in problems:
                print(f"  - {p}", file=sys.stderr)
            return 1
        loads = ", ".join(f"{b}: {spec.bus_load(b)[1]:.1%} worst case" for b in spec.buses)
        print(f"spec OK: {len(spec.frames)} frames, {len(spec.nodes)} nodes; {loads}; "
              f"{len(generated_files(spec))} generated files up to date")
        return 0
    if args.generate:
        from ammr.errors import SpecError
        from ammr.tools.codegen import write_generated

        if problems:
            raise SpecError(problems)
        written = write_generated(spec, args.root)
        print("\n".join(f"wrote {w}" for w in written) if written else "generated files are up to date")
        return 0
    print(format_table(spec))
    if problems:
        print(f"\n{len(problems)} problem(s); run `ammr spec --check` for the list", file=sys.stderr)
    return 0


def format_table(spec) -> str:
    from ammr.firmware_spec.spec import (CLASS_NAMES, NODE_MASK, NODE_SHIFT, frame_bits_nominal,
                                         frame_bits_worst_case)

    rows = [("ID", "name", "class", "sender", "period", "rate", "timeout", "DLC", "E2E", "bus")]
    for f in sorted(spec.frames.values(), key=lambda f: f.frame_id):
        period = "event" if f.is_event else f"{f.period_s * 1000:g} ms"
        rate = "" if f.is_event else f"{1 / f.period_s:g} Hz"
        timeout = f"{f.timeout_s * 1000:g} ms" if f.timeout_s else "-"
        e2e = f"0x{f.e2e_data_id:04X}" if f.has_e2e else "-"
        rows.append((f"0x{f.frame_id:03X}", f.name, CLASS_NAMES.get(f.frame_class, "?"), f.sender, period, rate,
                     timeout, str(f.dlc), e2e, ",".join(f.bus)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append("")
    for b in spec.buses.values():
        nominal, worst = spec.bus_load(b.name)
        n_frames = sum(1 / f.period_s for f in spec.bus_frames(b.name) if f.period_s > 0)
        lines.append(f"bus {b.name} ({b.bitrate // 1000} kbit/s, nodes {', '.join(b.nodes)}): {n_frames:.0f} frames/s, "
                     f"load {nominal:.1%} nominal ({frame_bits_nominal(8)} bits/frame), {worst:.1%} worst case "
                     f"({frame_bits_worst_case(8)} bits/frame); budget {b.max_load:.0%}")
    lines.append(f"filter one node's frames: can_id = node_id << {NODE_SHIFT}, can_mask = 0x{NODE_MASK:03X}")
    return "\n".join(lines)
