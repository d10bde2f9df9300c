"""The telemetry options of ``hild sim``: rig name, Zenoh endpoints, waiting for a subscriber.

Several simulated rigs can publish at once, each under its own name and on its own endpoint::

    hild sim --telemetry --rig rig1 --zenoh-listen tcp/127.0.0.1:7447
    hild sim --telemetry --rig rig2 --zenoh-listen tcp/127.0.0.1:7448
    hild view --zenoh-connect tcp/127.0.0.1:7447 --zenoh-connect tcp/127.0.0.1:7448

or towards one viewer that listens (``hild view --zenoh-listen tcp/127.0.0.1:7447``, then every
``hild sim --telemetry --rig NAME --zenoh-connect tcp/127.0.0.1:7447``). The defaults are the config's
``[telemetry]`` endpoints (loopback only in the shipped ``sim.toml``); ``--zenoh-connect`` without
``--zenoh-listen`` listens nowhere. Options are checked before anything is opened, and an error names the option.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Mapping
from typing import Any

from hild.errors import ConfigError
from hild.telemetry.config import check_endpoint, is_loopback
from hild.telemetry.errors import SchemaError
from hild.telemetry.schema import check_rig_name

log = logging.getLogger(__name__)

_ZENOH_OPTIONS = ("zenoh_listen", "zenoh_connect", "zenoh_mode", "wait_subscriber")


def add_options(p: argparse.ArgumentParser) -> None:
    """Add ``--rig``, ``--zenoh-listen``, ``--zenoh-connect``, ``--zenoh-mode`` and ``--wait-subscriber``."""
    g = p.add_argument_group("telemetry", "where `--telemetry` publishes (Zenoh); see docs/telemetry.md")
    g.add_argument(
        "--rig",
        default=None,
        metavar="NAME",
        help="rig name: the <rig> of the keys hild/<rig>/... and of --record (default: the config's [rig] name)",
    )
    g.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable, e.g. tcp/127.0.0.1:7448 (default: the config's, "
        "tcp/127.0.0.1:7447; none when --zenoh-connect is given)",
    )
    g.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to connect to (a viewer that listens, a router), repeatable",
    )
    g.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        default=None,
        help="Zenoh mode (default: the config's, peer); client goes through a router: --zenoh-connect only",
    )
    g.add_argument(
        "--wait-subscriber",
        type=float,
        default=0.0,
        metavar="S",
        help="before the loop starts, wait up to S seconds for a telemetry subscriber (default 0: do not wait)",
    )


def check_options(args: argparse.Namespace) -> None:
    """Raise :class:`ConfigError` naming the first bad telemetry option; nothing is opened before this passes."""
    if args.rig is not None:
        try:
            check_rig_name(args.rig)
        except SchemaError as err:
            raise ConfigError(f"--rig: {err}") from err
    for option, endpoints in (("--zenoh-listen", args.zenoh_listen), ("--zenoh-connect", args.zenoh_connect)):
        for ep in endpoints or ():
            try:
                check_endpoint(ep, option)
            except ConfigError as err:
                raise ConfigError(
                    f"{option} {ep!r}: expected proto/host:port (proto tcp, udp, tls or quic), e.g. tcp/127.0.0.1:7448"
                ) from err
    if not args.wait_subscriber >= 0 or args.wait_subscriber > 3600:
        raise ConfigError(f"--wait-subscriber {args.wait_subscriber}: expected 0 to 3600 seconds")
    if not args.telemetry:
        for name in _ZENOH_OPTIONS:
            value = getattr(args, name)
            if value not in (None, 0.0):
                raise ConfigError(f"--{name.replace('_', '-')} has no effect without --telemetry")
    if args.zenoh_mode == "client" and (args.zenoh_listen or not args.zenoh_connect):
        raise ConfigError("--zenoh-mode client: give at least one --zenoh-connect (the router) and no --zenoh-listen")


def overrides(args: argparse.Namespace) -> dict[str, dict[str, object]]:
    """Config overrides (section -> key -> value) from the checked options; validated again with the config."""
    out: dict[str, dict[str, Any]] = {}
    if args.rig is not None:
        out["rig"] = {"name": args.rig}
    if not args.telemetry:
        return out
    tel: dict[str, Any] = {"enabled": True}
    if args.zenoh_connect:
        tel["connect"] = list(args.zenoh_connect)
        tel["listen"] = list(args.zenoh_listen or [])
    elif args.zenoh_listen:
        tel["listen"] = list(args.zenoh_listen)
    if args.zenoh_mode is not None:
        tel["mode"] = args.zenoh_mode
    for ep in tel.get("listen", []):
        if not is_loopback(ep):
            log.warning("telemetry listens on %s: reachable beyond this machine", ep)
    out["telemetry"] = tel
    return out


def stats_line(stats: Mapping[str, object], rig: str) -> str:
    """One line of the publisher's counters for the run summary."""
    return (
        f"  telemetry  rig {rig}: {stats['rows_written']} rows written, {stats['rows_sent']} sent, "
        f"{stats['rows_lost']} lost, {stats['rows_failed']} failed; {stats['batches_sent']} batches, "
        f"{stats['bytes_sent'] / 1e3:.0f} kB, {stats['put_errors']} put errors, {stats['events_sent']} events, "
        f"{stats['queries_answered']} queries\n"
    )
