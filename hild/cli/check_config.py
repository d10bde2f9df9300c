"""``hild check-config PATH``: validate a daemon config and print what it resolves to."""

from __future__ import annotations

import argparse
import json

from hild.daemon.config import load_config


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "check-config",
        help="validate a daemon config file",
        description="Validate a daemon config (types, ranges, unknown keys, the files it names) "
        "without touching any bus. Exit status 0 if it is good, 2 if not.",
    )
    p.add_argument("path", help="config file (or a shipped name: sim, vcan, rig)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.path)
    print(f"{cfg.source}: ok")
    print(json.dumps(cfg.summary(), indent=2))
    return 0
