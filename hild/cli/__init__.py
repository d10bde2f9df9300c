"""The ``hild`` command line: one subcommand per module, each with ``add_parser`` and ``run``.

The registry below names each subcommand's module and its one-line help, so ``hild --help`` lists them all
without importing any: only the subcommand that runs (or whose ``--help`` is asked for) is imported, with its
dependencies (numpy, scipy, python-can, Zenoh, Rerun...). A subcommand whose extra is not installed is listed
all the same; asking for it names the extra to install.
"""

from __future__ import annotations

# First, before any other import: a SIGUSR1 (fault reset) while a daemon starts must not end the process (the
# imports below come after the handler on purpose).
# ruff: noqa: E402
from hild.host.signals import install_early

install_early()

import argparse
import importlib
import logging
import os
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from hild import __version__, extras
from hild.errors import ConfigError, HildError, MissingExtraError
from hild.host.logsetup import configure_logging
from hild.host.signals import CommandGuard, FatalSignal


#: Exit status when the standard output's reader went away: 128 + SIGPIPE, as a process the signal ended.
EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE


@dataclass(frozen=True)
class Command:
    """A subcommand: the module with its ``add_parser``, its help line, the extra it cannot run without."""

    module: str
    help: str
    extra: str | None = None
    #: runs the daemon: stop and fatal signals are guarded around it (:class:`hild.host.signals.CommandGuard`)
    daemon: bool = False


COMMANDS = {
    "simulate": Command(
        "hild.cli.simulate", "offline closed-loop simulation: compare controllers, Monte Carlo over plants"
    ),
    "check-config": Command("hild.cli.check_config", "validate a daemon config file"),
    "run": Command("hild.cli.run", "run the control daemon on the configured CAN bus", daemon=True),
    "sim": Command("hild.cli.sim", "the daemon against the embedded plant emulator (no hardware)", daemon=True),
    "view": Command("hild.telemetry.view", "plot rigs' telemetry live in Rerun", extra="view"),
    "excite": Command(
        "hild.cli.excite", "identification run: a chirp or multisine excitation, checked against the limits, recorded"
    ),
    "identify": Command(
        "hild.cli.identify",
        "estimate the plant (m, B, K, flow gain, beta_e/V_t, C_t, valve lag, noise, and a specimen's stiffness when "
        "the recording has the load cell's force) from a recording",
    ),
    "tune": Command(
        "hild.cli.tune",
        "tune the controllers' gains on the identified model by Monte Carlo; report against the current",
    ),
    "report": Command(
        "hild.cli.report", "a self-contained HTML report (or PDF) of a recorded program run, or of one test's runs"
    ),
    "ctl": Command("hild.cli.ctl", "operate a running daemon: start, hold, resume, stop, abort, reset, status, watch"),
}


def command_of(argv: Sequence[str]) -> str | None:
    """The subcommand an argument list names: its first word that is not an option (the top-level options take
    no value), if it is one of :data:`COMMANDS`."""
    for word in argv:
        if word == "--":
            continue
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def _missing(name: str) -> list[str]:
    extra = COMMANDS[name].extra
    return extras.missing(extra) if extra is not None else []


def _add_unavailable(sub: argparse._SubParsersAction, name: str, absent: list[str]) -> None:  # type: ignore[type-arg]
    cmd = COMMANDS[name]
    assert cmd.extra is not None
    message = f"hild {name} needs {', '.join(absent)} (not installed): {extras.install_hint(cmd.extra)}"
    p = sub.add_parser(name, help=cmd.help, description=f"{cmd.help}. Not available here: {message}.")
    p.add_argument("arguments", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    def refuse(args: argparse.Namespace) -> int:
        raise MissingExtraError(message)

    p.set_defaults(func=refuse)


def build_parser(load: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``hild`` for the subcommand ``load`` (:func:`command_of` the arguments): that one is its
    module's own parser (the module imported); every other is its help line alone, imported by nothing."""
    parser = argparse.ArgumentParser(
        prog="hild", description="Hardware-in-the-loop controller for electro-hydraulic servo axes (ESO-BSMC over CAN)"
    )
    parser.add_argument("--version", action="version", version=f"hild {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, cmd in COMMANDS.items():
        if name != load:
            sub.add_parser(name, help=cmd.help)
        elif absent := _missing(name):
            _add_unavailable(sub, name, absent)
        else:
            importlib.import_module(cmd.module).add_parser(sub)
    return parser


def _stdout_gone() -> bool:
    """Whether the standard output's reader went away; if so, stdout now goes to /dev/null, so that Python's
    own flush at exit finds nothing to complain about."""
    import select

    try:
        fd = sys.stdout.fileno()
        poll = select.poll()
        poll.register(fd, select.POLLOUT)
        gone = any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0))  # a pipe with no reader
    except (OSError, ValueError):
        return False
    if gone:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    return gone


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = command_of(argv)
    if command is not None and _missing(command) and not {"-h", "--help"} & set(argv):
        absent, extra = _missing(command), COMMANDS[command].extra
        assert extra is not None
        print(
            f"hild {command}: error: needs {', '.join(absent)} (not installed): {extras.install_hint(extra)}",
            file=sys.stderr,
        )
        return 1
    args = build_parser(load=command).parse_args(argv)
    configure_logging((logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)])
    guard = CommandGuard().install() if COMMANDS[args.command].daemon else None
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # here, so that a reader that went away is seen now (below), not at the interpreter's exit
    except BrokenPipeError:
        if not _stdout_gone():
            raise  # another pipe or socket than the standard output: not this case
        # The standard output's reader went away (``hild sim | head -c1``): nothing more can be said there, and
        # the work itself has ended (a daemon run with the valve null). Quietly, with the code of a process
        # ended by SIGPIPE, as a shell pipeline expects.
        return EXIT_BROKEN_PIPE
    except ConfigError as err:
        print(f"hild {args.command}: error: {err}", file=sys.stderr)
        return 2
    except HildError as err:
        print(f"hild {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hild {args.command}: interrupted", file=sys.stderr)
        return 130
    except FatalSignal as err:  # the daemon has nulled the valve (enable off) on its way out
        code = 128 + err.signum
    finally:
        if guard is not None:
            guard.restore()
    if guard is not None and guard.pending and code <= 128:  # it came after the daemon had stopped
        code = 128 + guard.pending
    if code > 128 and code - 128 in signal.valid_signals():  # a daemon run ended by a fatal signal
        name = signal.Signals(code - 128).name
        print(f"hild {args.command}: stopped by {name} (valve null, enable off)", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
