"""Telemetry configuration: the ``[telemetry]`` table of a daemon config, and the Zenoh config built from it.

Each key is declared once, in :class:`TelemetrySection` (the daemon's ``[telemetry]``; see ``docs/telemetry.md``)
and :class:`TelemetryConfig` (that plus the rig name, which a daemon config takes from ``[rig].name``). Nothing
listens beyond loopback unless an endpoint names another address. The bounds: ``batch_cycles`` at most 10,000
(10 s of rows in one message at 1 kHz), ``ring_cycles`` at most 10,000,000 (a few GB is the most a ring should
ever hold), ``drop_wait_us`` at most 1 s, ``close_timeout_s`` at most 60 s, ``status_rate`` at most 100 Hz.

The keys (generated from the models)::

{table}
"""

from __future__ import annotations

import ipaddress
import json
import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Literal, Self

from pydantic import Field, ValidationError, field_validator, model_validator

from hild.configcore import Section, field_table, problems, unit
from hild.errors import ConfigError
from hild.tables import fail
from hild.telemetry.errors import SchemaError
from hild.telemetry.schema import check_rig_name

if TYPE_CHECKING:
    import zenoh

DEFAULT_PORT = 7447
DEFAULT_LISTEN = (f"tcp/127.0.0.1:{DEFAULT_PORT}",)

_PREFIX_RE = re.compile(r"[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*")

_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic)/(\[[0-9A-Fa-f:.]+\]|[^/\[\]:]+):(\d{1,5})")


ENDPOINT_FORM = "proto/host:port (proto tcp, udp, tls or quic; e.g. 'tcp/127.0.0.1:7447')"


def _endpoint_ok(endpoint: object) -> bool:
    m = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    return m is not None and int(m.group(3)) <= 65535


def check_endpoint(endpoint: str, key: str) -> str:
    """Return ``endpoint`` if it reads ``proto/host:port`` (tcp, udp, tls, quic), else raise ConfigError."""
    if not _endpoint_ok(endpoint):
        raise ConfigError(f"telemetry.{key}: endpoint {endpoint!r} is not of the form {ENDPOINT_FORM}")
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


class TelemetrySection(Section):
    """The ``[telemetry]`` table of a daemon config (units in the key names)."""

    prefix: str = Field("hild", description="first chunk(s) of every key expression: hild/<rig>/...")
    enabled: bool = Field(True, description="publish at all")
    mode: Literal["peer", "client"] = Field("peer", description="Zenoh mode (client needs connect, listen = [])")
    listen: tuple[str, ...] = Field(
        DEFAULT_LISTEN, strict=False, description="endpoints to listen on ([] listens nowhere)"
    )
    connect: tuple[str, ...] = Field((), strict=False, description="endpoints to connect to, e.g. a router")
    multicast_scouting: bool = Field(False, description="Zenoh multicast scouting (sends to 224.0.0.224 on every NIC)")
    gossip: bool = Field(False, description="Zenoh gossip scouting")
    batch_cycles: int = Field(
        50, ge=1, le=10_000, description="rows per telemetry message", json_schema_extra=unit("cycles")
    )
    ring_cycles: int = Field(
        4096, ge=2, le=10_000_000, description="rows the ring holds before the oldest are lost",
        json_schema_extra=unit("cycles"),
    )  # fmt: skip
    congestion: Literal["drop", "block"] = Field("drop", description="congestion control of the publisher")
    drop_wait_us: int = Field(
        100, ge=0, le=1_000_000, description="how long a put may wait for a full queue before dropping",
        json_schema_extra=unit("us"),
    )  # fmt: skip
    close_timeout_s: float = Field(
        2.0, ge=0.0, le=60.0, description="bounded wait for the Zenoh session to close", json_schema_extra=unit("s")
    )
    status_rate: float = Field(
        5.0, gt=0.0, le=100.0, description="how often the daemon hands over a status", json_schema_extra=unit("Hz")
    )

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, value: str) -> str:
        if not _PREFIX_RE.fullmatch(value):
            raise ValueError("expected chunks of A-Z a-z 0-9 _ - separated by '/'")
        return value

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for ep in value:
            if not _endpoint_ok(ep):
                raise ValueError(f"endpoint {ep!r} is not of the form {ENDPOINT_FORM}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if self.mode == "client" and (self.listen or not self.connect):
            raise ValueError(
                f"telemetry.mode = 'client' needs listen = [] and at least one connect endpoint, "
                f"got listen = {list(self.listen)} and connect = {list(self.connect)}"
            )
        if self.ring_cycles < 2 * self.batch_cycles:
            raise ValueError(
                f"telemetry.ring_cycles = {self.ring_cycles}: must be at least twice "
                f"telemetry.batch_cycles = {self.batch_cycles}"
            )
        return self


class TelemetryConfig(TelemetrySection):
    """Validated telemetry settings: a ``[telemetry]`` table and the rig name. Made directly (tools, tests) or
    from a table; a wrong value raises :class:`~hild.errors.ConfigError` naming ``telemetry.<key>``."""

    rig: str = Field("rig", description="rig name, the <rig> of every key expression ([A-Za-z0-9_-])")
    #: Raw Zenoh ``"key": json5`` overrides (tests, tools); never read from a config file.
    extra: dict[str, str] = Field(default_factory=dict, exclude=True)

    @classmethod
    def refused(cls, err: ValidationError) -> Exception:
        return ConfigError("; ".join(problems(err, TelemetryConfig, "telemetry")))

    @field_validator("rig")
    @classmethod
    def _rig(cls, value: str) -> str:
        try:
            check_rig_name(value)
        except SchemaError as err:
            raise ValueError(str(err)) from err
        return value

    @classmethod
    def from_table(cls, table: Mapping[str, object], source: str = "[telemetry]") -> TelemetryConfig:
        """Validate a ``[telemetry]`` table (from TOML) and build the config; ConfigError names the key."""
        if "extra" in table:
            raise ConfigError(f"{source}: unknown key 'telemetry.extra'")
        try:
            return cls.model_validate(dict(table))
        except ValidationError as err:
            raise fail(source, problems(err, TelemetryConfig, "telemetry")) from err

    def summary(self) -> dict[str, object]:
        """Plain-data summary (answered by the query key)."""
        d = self.model_dump(exclude={"extra"})
        d["listen"], d["connect"] = list(self.listen), list(self.connect)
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
) -> zenoh.Config:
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


def zenoh_config_for(cfg: TelemetryConfig) -> zenoh.Config:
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


__doc__ = (__doc__ or "").format(table="\n".join("    " + line for line in field_table(TelemetryConfig).splitlines()))


#: Units of a memory size, as Rerun reads them (``2GB``, ``2GiB``, ``512MiB``).
_MEMORY_UNITS = {
    "B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "TB": 10**12, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30,
    "TIB": 2**40,
}  # fmt: skip
#: Smallest memory limit of a viewer that can hold one rig's window [bytes].
MIN_MEMORY_LIMIT = 64 * 2**20


def memory_limit(text: str) -> str:
    """A memory limit of the viewer (``hild view --memory-limit``), checked: a size (``2GiB``, ``512MB``; at
    least 64 MiB) or a share of the host's memory (``25%``, 1-100%); returned as given. ValueError otherwise."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*(%|[KMGT]?i?B)?\s*", text, flags=re.IGNORECASE)
    if m is None or (m.group(2) or "B").upper() not in (*_MEMORY_UNITS, "%") or len(text) > 32:
        raise ValueError(f"{text!r} is not a memory size: expected e.g. 2GiB, 512MB or 25%")
    value, unit_ = float(m.group(1)), (m.group(2) or "B").upper()
    if unit_ == "%":
        if not 1.0 <= value <= 100.0:
            raise ValueError(f"{text!r}: a share of the host's memory is 1% to 100%")
    elif value * _MEMORY_UNITS[unit_] < MIN_MEMORY_LIMIT:
        raise ValueError(f"{text!r} is below {MIN_MEMORY_LIMIT // 2**20} MiB, too little for a viewer")
    return text.strip()
