"""``hild check-config PATH``: validate a daemon config and print what it resolves to."""

from __future__ import annotations

import argparse
import json
import sys

from drivers.can_driver import CanDriver
from drivers.errors import DriverConfigError, ProtocolError
from hild.daemon.config import load_config


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "check-config",
        help="validate a daemon config file",
        description="Validate a daemon config (types, ranges, unknown keys, the files it names; the DBC is "
        "loaded and checked as the daemon's start-up does) without touching any bus. Exit status 0 if it is "
        "good, 2 if not.",
    )
    p.add_argument("path", help="config file (or a shipped name: sim, vcan, rig)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.path)
    from hild.app.startup import check_latch_named, check_loop_acts_on

    check_latch_named(cfg)  # a ConfigError: exit 2 with the message, as for any bad key
    check_loop_acts_on(cfg)  # what the start-up refuses too
    try:
        CanDriver(cfg.can)  # what the daemon's start-up builds before it opens the bus: loads and checks the DBC
    except (ProtocolError, DriverConfigError) as err:
        where = f"can.dbc = {str(cfg.can.dbc)!r}: " if str(cfg.can.dbc) not in str(err) else ""
        print(f"hild check-config: error: {cfg.source}: {where}{err}", file=sys.stderr)
        return 2
    print(f"{cfg.source}: ok")
    print(json.dumps(cfg.summary(), indent=2))
    return 0
