"""``hild run``: the daemon on a rig (or on vcan0 against ``hild-sim``), as systemd runs it."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from hild.app.startup import open_daemon
from hild.cli.common import (
    EXIT_STATUS_HELP,
    MAX_DURATION_S,
    bounded_float,
    check_dbc,
    check_output,
    check_timed_cycles,
    daemon_exit_code,
    warn_overrides,
    write_output,
)
from hild.daemon.config import load_config
from hild.daemon.runmetrics import run_metrics

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "run",
        help="run the control daemon on the configured CAN bus",
        description="Run the control daemon: real-time set-up, CAN driver, supervisor and loop. It comes up in "
        "READY (valve null) and moves only when an operator starts a program (`hild ctl start`). "
        "Stops on SIGTERM/SIGINT (valve null, enable off); SIGUSR1 resets a latched fault. " + EXIT_STATUS_HELP,
    )
    p.add_argument("--config", default="rig", metavar="PATH", help="daemon config (default: the shipped rig.toml)")
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, MAX_DURATION_S, "s"),
        default=None,
        metavar="S",
        help=f"stop after S seconds of control, at most {MAX_DURATION_S:g} (default: the config's, 0 = until stopped)",
    )
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the run report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_output("--json", args.json, stdout=True)
    overrides = {"loop": {"duration": args.duration}} if args.duration is not None else None
    cfg = load_config(args.config, overrides)  # all-or-nothing: nothing is opened before this passes
    where = "--duration" if args.duration is not None else f"{cfg.source}: loop.duration"
    check_timed_cycles(cfg.loop.duration, cfg.loop.rate, where)
    check_dbc(cfg.can.dbc, cfg.source)
    warn_overrides(cfg)
    from hild.paths import runtime_dir

    with open_daemon(cfg, ctl_socket=runtime_dir() / f"{cfg.rig.name}.sock") as session:
        result = session.run()
    out = {
        "report": _report_dict(result.report),
        "metrics": run_metrics(cfg, result.rows, result.report),
        "bus": result.bus,
    }
    if args.json is not None:
        write_output("--json", args.json, json.dumps(out, indent=2) + "\n")
    else:
        print(json.dumps(out, indent=2), file=sys.stderr)
    return daemon_exit_code(result.report)


def _report_dict(report) -> dict:
    from dataclasses import asdict

    return asdict(report)
