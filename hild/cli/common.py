"""Argument types and progress output shared by the subcommands."""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from hild.daemon.loop import RunReport

#: Exit status of a daemon run (``hild run``, ``hild sim``) that ended with a fault latched.
EXIT_FAULT = 3
EXIT_STATUS_HELP = (
    "Exit status: 0 stopped with no fault latched, 1 an error, 2 a bad config or argument, 3 stopped with a "
    "fault latched, 128+N a fatal signal N."
)


def daemon_exit_code(report: RunReport) -> int:
    """How a daemon run ended: its own code, else 3 with a fault latched."""
    if report.exit_code:
        return report.exit_code
    return EXIT_FAULT if report.fault != "NONE" else 0


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from err
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive, finite number")
    return v


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from err
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive integer")
    return v


def nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from err
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def fraction(text: str) -> float:
    v = positive_float(text)
    if v >= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be in (0, 1)")
    return v


class Progress:
    """Progress of a long job on stderr: a rewritten line on a terminal, a line every few seconds otherwise."""

    def __init__(self, total: int, label: str = "", stream: TextIO | None = None, quiet: bool = False) -> None:
        self.total = max(total, 1)
        self.done = 0
        self.label = label
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.tty = self.stream.isatty()
        self.t0 = time.monotonic()
        self._last = -math.inf

    def advance(self, what: str = "", step: int = 1) -> None:
        self.done += step
        self.show(what)

    def fraction(self, done: float, what: str = "") -> None:
        """Show ``done`` (0..1) of the current item as part of the whole."""
        self.show(what, extra=done)

    def show(self, what: str = "", extra: float = 0.0) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        frac = min((self.done + extra) / self.total, 1.0)
        if not self.tty and now - self._last < 5.0 and frac < 1.0:
            return
        self._last = now
        elapsed = now - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else math.nan
        text = f"{self.label} {frac * 100:5.1f}% {what} ({elapsed:.1f} s, ~{eta:.0f} s left)"
        if self.tty:
            self.stream.write("\r" + text.ljust(100)[:120])
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if not self.quiet and self.tty:
            self.stream.write("\n")
            self.stream.flush()
