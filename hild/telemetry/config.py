"""Telemetry configuration: the ``[telemetry]`` table of a daemon config, and the Zenoh config built from it.

Keys (all optional; see ``docs/telemetry.md``):

``rig``                rig name, the ``<rig>`` of every key expression (``[A-Za-z0-9_-]``, default ``"rig"``)
``prefix``             first chunk(s) of every key expression (default ``"hild"``: ``hild/<rig>/...``)
``enabled``            publish at all (default true)
``mode``               Zenoh mode, ``"peer"`` (default) or ``"client"`` (client needs ``connect``)
``listen``             endpoints to listen on (default ``["tcp/127.0.0.1:7447"]``; ``[]`` listens nowhere)
``connect``            endpoints to connect to, e.g. a router (default none)
``multicast_scouting`` enable Zenoh multicast scouting (default false: it sends to 224.0.0.224 on every NIC)
``gossip``             enable Zenoh gossip scouting (default false)
``batch_cycles``       rows per telemetry message (default 50: 50 ms at 1 kHz)
``ring_cycles``        rows the ring holds before the oldest are lost (default 4096)
``congestion``         ``"drop"`` (default) or ``"block"`` for the telemetry publisher
``drop_wait_us``       how long a put may wait for a full queue before dropping (default 100 us)
``close_timeout_s``    bounded wait for the Zenoh session to close (default 2 s)
``status_rate``        how often the daemon hands over a status, Hz (default 5; read by the daemon)

Nothing listens beyond loopback unless an endpoint names another address.
"""

from __future__ import annotations

import ipaddress
import json
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from hild.errors import ConfigError
from hild.schema import Field, validate
from hild.telemetry.errors import SchemaError
from hild.telemetry.schema import check_rig_name

DEFAULT_PORT = 7447
DEFAULT_LISTEN = (f"tcp/127.0.0.1:{DEFAULT_PORT}",)

#: Spec of the ``[telemetry]`` table, for :func:`hild.schema.validate`.
TELEMETRY_SPEC: dict[str, Field] = {
    "rig": Field(str, default="rig"),
    "prefix": Field(str, default="hild"),
    "enabled": Field(bool, default=True),
    "mode": Field(str, default="peer", choices=("peer", "client")),
    "listen": Field(list, default=list(DEFAULT_LISTEN), item=str),
    "connect": Field(list, default=[], item=str),
    "multicast_scouting": Field(bool, default=False),
    "gossip": Field(bool, default=False),
    "batch_cycles": Field(int, default=50, min=1, max=10_000, unit="cycles"),
    "ring_cycles": Field(int, default=4096, min=2, max=10_000_000, unit="cycles"),
    "congestion": Field(str, default="drop", choices=("drop", "block")),
    "drop_wait_us": Field(int, default=100, min=0, max=1_000_000, unit="us"),
    "close_timeout_s": Field(float, default=2.0, min=0.0, max=60.0, unit="s"),
    "status_rate": Field(float, default=5.0, min=0.0, min_exclusive=True, max=100.0, unit="Hz"),
}

_PREFIX_RE = re.compile(r"[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*")

_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic)/(\[[0-9A-Fa-f:.]+\]|[^/\[\]:]+):(\d{1,5})")


def check_endpoint(endpoint: str, key: str) -> str:
    """Return ``endpoint`` if it reads ``proto/host:port`` (tcp, udp, tls, quic), else raise ConfigError."""
    m = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is None or int(m.group(3)) > 65535:
        raise ConfigError(
            f"telemetry.{key}: endpoint {endpoint!r} is not of the form proto/host:port "
            "(proto tcp, udp, tls or quic; e.g. 'tcp/127.0.0.1:7447')"
        )
    return endpoint


def check_prefix(prefix: str, key: str) -> str:
    """Return ``prefix`` if it is ``/``-separated chunks of ``[A-Za-z0-9_-]``, else raise ConfigError."""
    if not isinstance(prefix, str) or not _PREFIX_RE.fullmatch(prefix):
        raise ConfigError(f"{key} = {prefix!r}: expected chunks of A-Z a-z 0-9 _ - separated by '/'")
    return prefix


def is_loopback(endpoint: str) -> bool:
    """Whether an endpoint's host is a loopback address or ``localhost``."""
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        return False
    host = m.group(2).strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class TelemetryConfig:
    """Validated telemetry settings (units in the key names); see the module docstring for each key."""

    rig: str = "rig"
    prefix: str = "hild"
    enabled: bool = True
    mode: str = "peer"
    listen: tuple[str, ...] = DEFAULT_LISTEN
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False
    batch_cycles: int = 50
    ring_cycles: int = 4096
    congestion: str = "drop"
    drop_wait_us: int = 100
    close_timeout_s: float = 2.0
    status_rate: float = 5.0
    extra: Mapping[str, str] = field(default_factory=dict)  # raw Zenoh "key": json5 overrides (tests, tools)

    def __post_init__(self) -> None:
        try:
            check_rig_name(self.rig)
        except SchemaError as err:
            raise ConfigError(f"telemetry.rig: {err}") from err
        check_prefix(self.prefix, "telemetry.prefix")
        for ep in self.listen:
            check_endpoint(ep, "listen")
        for ep in self.connect:
            check_endpoint(ep, "connect")
        if self.mode == "client" and (self.listen or not self.connect):
            raise ConfigError(
                f"telemetry.mode = 'client' needs listen = [] and at least one connect endpoint, "
                f"got listen = {list(self.listen)} and connect = {list(self.connect)}"
            )
        if self.mode not in ("peer", "client"):
            raise ConfigError(f"telemetry.mode = {self.mode!r}: expected 'peer' or 'client'")
        if self.ring_cycles < 2 * self.batch_cycles:
            raise ConfigError(
                f"telemetry.ring_cycles = {self.ring_cycles}: must be at least twice "
                f"telemetry.batch_cycles = {self.batch_cycles}"
            )

    @classmethod
    def from_table(cls, table: Mapping[str, Any], source: str = "[telemetry]") -> TelemetryConfig:
        """Validate a ``[telemetry]`` table (from TOML) and build the config; ConfigError names the key."""
        v = validate(table, TELEMETRY_SPEC, source, path="telemetry")
        v["listen"] = tuple(v["listen"])
        v["connect"] = tuple(v["connect"])
        return cls(**v)

    def summary(self) -> dict[str, Any]:
        """Plain-data summary (answered by the query key)."""
        d = asdict(self)
        d["listen"], d["connect"] = list(self.listen), list(self.connect)
        d.pop("extra")
        return d


def zenoh_config(
    mode: str,
    listen: tuple[str, ...] | list[str],
    connect: tuple[str, ...] | list[str],
    *,
    multicast_scouting: bool = False,
    gossip: bool = False,
    drop_wait_us: int | None = None,
    extra: Mapping[str, str] | None = None,
) -> Any:
    """A ``zenoh.Config`` with every network-facing setting made explicit.

    Listen endpoints are always set (Zenoh's own default for a peer is every interface), multicast scouting
    and gossip are off unless asked for, and Zenoh's shared-memory transport is off (rows go over loopback
    TCP, whose behaviour under a stalled reader is the one measured).
    """
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    c.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    c.insert_json5("transport/shared_memory/enabled", "false")
    if drop_wait_us is not None:
        c.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(int(drop_wait_us)))
    for key, value in (extra or {}).items():
        c.insert_json5(key, value)
    return c


def zenoh_config_for(cfg: TelemetryConfig) -> Any:
    """The Zenoh config of a daemon's telemetry session."""
    return zenoh_config(
        cfg.mode,
        cfg.listen,
        cfg.connect,
        multicast_scouting=cfg.multicast_scouting,
        gossip=cfg.gossip,
        drop_wait_us=cfg.drop_wait_us,
        extra=cfg.extra,
    )
