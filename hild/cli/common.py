"""Argument types and progress output shared by the subcommands."""

from __future__ import annotations

import argparse
import math
import contextlib
import os
import stat
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from hild.errors import ConfigError, OutputError

if TYPE_CHECKING:
    from hild.daemon.config import DaemonConfig
    from hild.daemon.loop import RunReport

#: Exit status of a daemon run (``hild run``, ``hild sim``) that ended with a fault latched.
EXIT_FAULT = 3
EXIT_STATUS_HELP = (
    "Exit status: 0 stopped with no fault latched, 1 an error (an output that could not be written after the run "
    "included), 2 a bad config or argument, 3 stopped with a fault latched, 128+N a fatal signal N; 141 "
    "(128+SIGPIPE), quietly, when the standard output's reader went away."
)


#: Largest seed accepted on the command line (numpy's generators take any; 32 bits keep them printable and portable).
MAX_SEED = 2**32 - 1
#: Most cycles of a timed daemon run (``hild run --duration``, ``hild sim``): the daemon preallocates a row of
#: telemetry (122 B) and of timing (40 B) for every cycle of it, and the run's metrics copy the rows once more;
#: 1.8 million cycles (30 min at 1 kHz) is about 0.6 GB. Longer runs: ``duration = 0``, until stopped.
MAX_TIMED_CYCLES = 1_800_000
#: Longest run or simulation a command line asks for [s] (the cycle bound above applies too).
MAX_DURATION_S = 3600.0
#: Most steps of one offline run (``hild simulate``): it keeps ~200 B of Python floats per step (5e5: 0.1 GB)
#: and computes ~20-50 us per step (5e5: 10-25 s per run).
MAX_RUN_STEPS = 500_000
#: Most plants x steps of one vectorised batch (Monte Carlo, tuning): two float64 arrays of that size (0.8 GB).
MAX_BATCH_SAMPLES = 50_000_000
#: Most plants of one batch, most seeds, most loop-delay samples a command line asks for.
MAX_PLANTS = 10_000
MAX_SEEDS = 1000
MAX_DELAY = 1000


def check_run_steps(duration: float, rate: float, where: str) -> None:
    """Raise :class:`ConfigError` if one offline run of ``duration`` s at ``rate`` Hz is too many steps."""
    steps = duration * rate
    if steps > MAX_RUN_STEPS:
        raise ConfigError(
            f"{where}: {duration:g} s at {rate:g} Hz is {steps:.3g} steps per run: at most {MAX_RUN_STEPS} "
            f"(memory and time grow with it; lower --duration or --rate)"
        )


def check_batch(plants: int, duration: float, rate: float, where: str) -> None:
    """Raise :class:`ConfigError` if a batch of ``plants`` runs of ``duration`` s at ``rate`` Hz is too large."""
    samples = plants * (duration * rate + 1)
    if samples > MAX_BATCH_SAMPLES:
        raise ConfigError(
            f"{where}: {plants} plants x {duration:g} s at {rate:g} Hz is {samples:.3g} samples per batch: at most "
            f"{MAX_BATCH_SAMPLES:.3g} ({MAX_BATCH_SAMPLES * 16 / 1e9:g} GB of arrays); fewer plants or a shorter run"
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


def bounded_float(lo: float, hi: float, unit: str, lo_open: bool = True) -> Callable[[str], float]:
    """argparse type: a finite number in ``(lo, hi]`` (``[lo, hi]`` with ``lo_open=False``)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from err
        low_ok = v > lo if lo_open else v >= lo
        if not (math.isfinite(v) and low_ok and v <= hi):
            raise argparse.ArgumentTypeError(
                f"{text!r} is outside {'(' if lo_open else '['}{lo:g}, {hi:g}] {unit}".rstrip()
            )
        return v

    return parse


def bounded_int(lo: int, hi: int, what: str = "") -> Callable[[str], int]:
    """argparse type: an integer in ``[lo, hi]``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from err
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text!r} is outside [{lo}, {hi}]{' ' + what if what else ''}")
        return v

    return parse


seed = bounded_int(0, MAX_SEED)


def model_bounds(model: type, field: str) -> tuple[float, float, bool]:
    """The ``(lo, hi, lo_open)`` a config model declares for ``field`` (its ``ge``/``gt`` and ``le``), so that
    an option that replaces the key is bounded as the key is."""
    import annotated_types

    lo, hi, lo_open = -math.inf, math.inf, False
    for m in model.model_fields[field].metadata:  # type: ignore[attr-defined]
        if isinstance(m, annotated_types.Ge):
            lo, lo_open = float(m.ge), False  # type: ignore[arg-type]
        elif isinstance(m, annotated_types.Gt):
            lo, lo_open = float(m.gt), True  # type: ignore[arg-type]
        elif isinstance(m, annotated_types.Le):
            hi = float(m.le)  # type: ignore[arg-type]
    return lo, hi, lo_open


def field_type(model: type, field: str) -> Callable[[str], float]:
    """argparse type of an option that replaces ``model``'s ``field``: bounded and in the unit the field declares,
    so the option and the key cannot disagree."""
    from hild.configcore import unit_of

    lo, hi, lo_open = model_bounds(model, field)
    return bounded_float(lo, hi, unit_of(model.model_fields[field]), lo_open=lo_open)  # type: ignore[attr-defined]


def rig_name(text: str) -> str:
    """argparse type of a rig name (``--rig``): 1-64 characters of A-Z a-z 0-9 _ - (it names a socket file and
    a key expression: ``../../etc`` is refused, exit 2)."""
    from hild.telemetry.errors import SchemaError
    from hild.telemetry.schema import check_rig_name

    try:
        return check_rig_name(text)
    except SchemaError as err:
        raise argparse.ArgumentTypeError(str(err)) from err




def check_timed_cycles(duration: float, rate: float, where: str, until_stopped: bool = True) -> None:
    """Raise :class:`ConfigError` if a timed run of ``duration`` s at ``rate`` Hz would keep too many cycles."""
    cycles = duration * rate
    if cycles > MAX_TIMED_CYCLES:
        raise ConfigError(
            f"{where}: {duration:g} s at {rate:g} Hz is {cycles:.3g} cycles; a timed run keeps every cycle's row "
            f"in memory: at most {MAX_TIMED_CYCLES} cycles ({MAX_TIMED_CYCLES / 60_000:g} min at 1 kHz)"
            + ("; duration 0 runs until stopped" if until_stopped else "")
        )


def check_dbc(dbc: str | Path | None, source: str, emulator: bool = False) -> None:
    """Raise :class:`ConfigError` unless the DBC ``dbc`` loads and has every message and signal the CAN driver
    (and, with ``emulator``, the plant emulator) uses: a bad DBC is a bad config, refused before any bus opens."""
    from drivers.can_driver import EXPECTED_SIGNALS as DRIVER_SIGNALS
    from drivers.codec import Protocol
    from drivers.errors import ProtocolError
    from drivers.signals import ProtocolMap
    from hild import paths

    if dbc is None:
        dbc = paths.shipped_dbc()
    users = [("the CAN driver", DRIVER_SIGNALS)]
    if emulator:
        from sim_target.sensors import EXPECTED_SIGNALS as EMULATOR_SIGNALS

        users.append(("the emulator", EMULATOR_SIGNALS))
    try:
        protocol = Protocol.load(dbc)
        for user, expected in users:
            for name, signals in expected.items():
                protocol.require(name, signals, user)
        ProtocolMap(protocol)  # and which node sends and receives each message
    except ProtocolError as err:
        raise ConfigError(f"{source}: can.dbc {dbc}: {err}") from err


def check_output(
    option: str, path: Path | None, suffixes: tuple[str, ...] = (), *, stdout: bool = False
) -> None:
    """Raise :class:`ConfigError` unless ``path`` (an output file) can be written, before anything runs: its
    directory exists and is writable, it is not a directory, it is a regular file if it exists (a FIFO would
    hang the command after its run, a device such as /dev/full fail it), and it ends in one of ``suffixes`` if
    given. ``stdout``: ``-`` names the standard output."""
    if path is None or (stdout and str(path) == "-"):
        return
    if suffixes and path.suffix.lower() not in suffixes:
        raise ConfigError(f"{option} {path}: expected a {' or '.join(suffixes)} path")
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory, expected a file path")
    if path.exists() and not path.is_file():
        kind = "a FIFO" if stat.S_ISFIFO(path.stat().st_mode) else "not a regular file (a device or a socket)"
        raise ConfigError(
            f"{option} {path}: is {kind}; an output is a regular file" + (" or - (standard output)" if stdout else "")
        )
    if not parent.is_dir():
        raise ConfigError(f"{option} {path}: directory {parent} does not exist")
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{option} {path}: the file is not writable")
    if not path.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: directory {parent} is not writable")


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


def warn_overrides(cfg: DaemonConfig) -> None:
    """Log every key of ``safety.override`` (a bound the rig engineer lifted) as a WARNING, at start."""
    import logging

    for line in cfg.overridden():
        logging.getLogger("hild.config").warning("%s: %s", cfg.source, line)


@contextlib.contextmanager
def writing(option: str, path: Path | str) -> Iterator[None]:
    """Around the writing of an output after the work is done: an :class:`OSError` (a full disk: ENOSPC, a
    failing device) becomes :class:`OutputError` naming the option, the path and the reason (one line, exit 1)."""
    try:
        yield
    except OSError as err:
        if isinstance(err, BrokenPipeError) and str(path) == "-":
            raise  # the standard output's reader went away: the command ends quietly (hild.cli.main)
        reason = err.strerror or type(err).__name__
        raise OutputError(f"{option} {path}: not written ({reason}); the run itself had ended") from err


def write_output(option: str, path: Path, text: str) -> None:
    """Write ``text`` to the output ``path`` (``-``: the standard output) after the work, as :func:`writing`."""
    with writing(option, path):
        if str(path) == "-":
            sys.stdout.write(text)
            sys.stdout.flush()
        else:
            path.write_text(text)
