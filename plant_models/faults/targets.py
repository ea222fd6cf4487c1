"""What a fault's target names, resolved against the spec: frames (name, family, ID or ``*``),
nodes (spec key or DBC name), wheels (``1..4`` or the signals' ``fl``/``fr``/``rr``/``rl``) and
arm joints (``1..n``). Each function returns the resolved value or raises
:class:`~ammr.errors.InputError` naming the field and listing what would have been valid."""

from __future__ import annotations

from ammr.errors import InputError
from ammr.firmware_spec.spec import Spec

__all__ = ["ANY", "frames_of", "node_of", "wheel_names", "wheel_of", "joint_of", "default_spec"]

ANY = "*"


def default_spec() -> Spec:
    from ammr.firmware_spec import default_spec as shipped

    return shipped()


def frames_of(spec: Spec, target: str, what: str = "target") -> tuple[int, ...] | None:
    """Arbitration IDs a frame target names (None: every frame)."""
    if target == ANY:
        return None
    if target in spec.frames:
        return (spec.frames[target].frame_id,)
    if target in spec.families:
        return tuple(f.frame_id for f in spec.families[target])
    low = target.lower()
    for name, f in spec.frames.items():
        if name.lower() == low:
            return (f.frame_id,)
    for name, fam in spec.families.items():
        if name.lower() == low:
            return tuple(f.frame_id for f in fam)
    try:
        fid = int(target, 0)
    except ValueError:
        fid = None
    if fid is not None:
        if not 0 <= fid <= 0x7FF:
            raise InputError(f"{what} {target!r}: a standard CAN ID is 0..0x7FF", field=what, value=target)
        return (fid,)
    fams = [n for n, fam in spec.families.items() if len(fam) > 1]
    raise InputError(f"unknown frame {what} {target!r}: not a frame name, family or ID of the spec "
                     f"(frames: {', '.join(spec.frames)}; families: {', '.join(fams)}; or an ID like 0x220, or *)",
                     field=what, value=target)


def node_of(spec: Spec, target: str, what: str = "target") -> str:
    """The spec node key a node target names."""
    if target in spec.nodes:
        return target
    for name, n in spec.nodes.items():
        if target.lower() in (name.lower(), n.dbc_name.lower()):
            return name
    raise InputError(f"unknown node {what} {target!r} (nodes: {', '.join(spec.nodes)})", field=what, value=target)


def is_node(spec: Spec, target: str) -> bool:
    try:
        node_of(spec, target)
    except InputError:
        return False
    return True


def wheel_names(spec: Spec) -> tuple[str, ...]:
    """The plant's wheel slots (robot.toml wheel_order) by the names the signals use: fl, fr, rr, rl."""
    from ammr.firmware_spec.robot import WHEEL_TOKENS

    return tuple(WHEEL_TOKENS[w] for w in spec.robot.base.wheel_order)


def wheel_of(spec: Spec, target: str) -> int:
    """The 0-based wheel slot a wheel target names."""
    names = wheel_names(spec)
    t = target.lower()
    if t in names:
        return names.index(t)
    if t.isdigit() and 1 <= int(t) <= len(names):
        return int(t) - 1
    raise InputError(f"unknown wheel {target!r} (wheels 1..{len(names)} or {', '.join(names)})", field="target",
                     value=target)


def joint_of(spec: Spec, target: str, n: int | None = None) -> int:
    """The 0-based joint index a joint target names (``n`` joints, default the spec's)."""
    n = n if n is not None else len(spec.joint_limits.velocity_max_rad_s)
    t = target.lower().removeprefix("joint").removeprefix("j")
    if t.isdigit() and 1 <= int(t) <= n:
        return int(t) - 1
    raise InputError(f"unknown joint {target!r} (joints 1..{n})", field="target", value=target)
