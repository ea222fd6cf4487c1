"""argparse value types shared by the subcommands (a bad value is argparse's usage error)."""

from __future__ import annotations

import argparse

__all__ = ["positive_int", "nonneg_float", "positive_float"]


def positive_int(text: str) -> int:
    """An integer > 0 (decimal, or 0x/0o/0b prefixed)."""
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def nonneg_float(text: str) -> float:
    """A finite number >= 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0."""
    v = nonneg_float(text)
    if v == 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


class StopOnSignals:
    """SIGINT and SIGTERM set ``self.stop`` instead of raising, for a long-running command's loop;
    the previous handlers come back on exit. Outside the main thread (an embedding program) its
    own handlers stay."""

    def __init__(self) -> None:
        self.stop = False
        self._old: dict = {}

    def _handler(self, signum, frame) -> None:  # noqa: ARG002 - a signal handler's signature
        self.stop = True

    def __enter__(self) -> "StopOnSignals":
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, h in self._old.items():
            signal.signal(sig, h)


def add_reader_option(group: argparse._ArgumentGroup) -> None:
    """``--reader loop|thread``: who reads a socketcan bus (the runner's ``inline_rx``)."""
    group.add_argument("--reader", choices=("loop", "thread"), default="loop",
                       help="who reads a socketcan bus: the loop thread itself with select (default: no thread "
                            "switch per burst), or a reader thread (the mode of every other interface)")


def add_rx_coalesce_option(group: argparse._ArgumentGroup) -> None:
    """``--rx-coalesce S``: the runner's ``rx_coalesce_s`` (socketcan read by the loop)."""
    from ammr.runtime.realtime import DEFAULT_RX_COALESCE_S

    group.add_argument("--rx-coalesce", type=_seconds, default=None, metavar="S",
                       help="with --reader loop: within S seconds of its next deadline the loop does not wake for a "
                            f"frame, it reads them at the deadline with the kernel's receive times (default "
                            f"{DEFAULT_RX_COALESCE_S:g}; 0: wake for every frame)")


def _seconds(text: str) -> float:
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number of seconds >= 0")
    return v


def inline_rx(args: argparse.Namespace) -> bool | None:
    """The runner's ``inline_rx`` for ``--reader``."""
    return None if getattr(args, "reader", "loop") == "loop" else False
