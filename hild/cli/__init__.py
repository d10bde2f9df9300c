"""The ``hild`` command line: one subcommand per module, each with ``add_parser`` and ``run``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from hild import __version__
from hild.errors import ConfigError, HildError
from hild.host.logsetup import configure_logging

#: subcommand -> module (imported lazily, so ``hild simulate`` does not import zenoh or rerun)
COMMANDS = {
    "simulate": "hild.cli.simulate",
    "check-config": "hild.cli.check_config",
    "run": "hild.cli.run",
    "sim": "hild.cli.sim",
    "view": "hild.telemetry.view",
    "excite": "hild.cli.excite",
    "identify": "hild.cli.identify",
    "tune": "hild.cli.tune",
    "ctl": "hild.cli.ctl",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hild", description="Hardware-in-the-loop controller for electro-hydraulic servo axes (ESO-BSMC over CAN)"
    )
    parser.add_argument("--version", action="version", version=f"hild {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for _name, module in COMMANDS.items():
        importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging((logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)])
    try:
        return int(args.func(args) or 0)
    except ConfigError as err:
        print(f"hild {args.command}: error: {err}", file=sys.stderr)
        return 2
    except HildError as err:
        print(f"hild {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hild {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
