"""Telemetry config: loopback and no scouting by default, every bad key named."""

from __future__ import annotations

import json

import pytest

from hild.errors import ConfigError
from hild.telemetry.config import TelemetryConfig, is_loopback, zenoh_config, zenoh_config_for


def test_defaults_listen_on_loopback_only_and_scout_nowhere() -> None:
    cfg = TelemetryConfig.from_table({})
    assert cfg.listen == ("tcp/127.0.0.1:7447",) and cfg.connect == ()
    assert all(is_loopback(ep) for ep in cfg.listen)
    assert (cfg.mode, cfg.multicast_scouting, cfg.gossip, cfg.congestion) == ("peer", False, False, "drop")
    z = zenoh_config_for(cfg)
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("scouting/gossip/enabled")) is False
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(z.get_json("connect/endpoints")) == []
    assert json.loads(z.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(z.get_json("transport/link/tx/queue/congestion_control/drop/wait_before_drop")) == 100


def test_scouting_only_when_asked_for() -> None:
    z = zenoh_config("peer", [], ["tcp/127.0.0.1:7447"], multicast_scouting=True, gossip=True)
    assert json.loads(z.get_json("scouting/multicast/enabled")) is True
    assert json.loads(z.get_json("scouting/gossip/enabled")) is True


def test_the_daemon_table_of_the_rig_config_is_accepted() -> None:
    cfg = TelemetryConfig.from_table({"enabled": True, "prefix": "hild", "mode": "peer", "rig": "bench-3",
                                      "listen": ["tcp/127.0.0.1:7447"], "connect": [], "batch_cycles": 50,
                                      "status_rate": 5.0, "multicast_scouting": False})  # fmt: skip
    assert cfg.rig == "bench-3" and cfg.summary()["listen"] == ["tcp/127.0.0.1:7447"]


@pytest.mark.parametrize(
    ("table", "match"),
    [({"listen": ["127.0.0.1:7447"]}, r"telemetry.listen = \['127.0.0.1:7447'\]: endpoint '127.0.0.1:7447'"),
     ({"connect": ["tcp/host:99999"]}, "telemetry.connect"),
     ({"rig": "a/b"}, "telemetry.rig"),
     ({"prefix": "hild/"}, "telemetry.prefix"),
     ({"mode": "router"}, "telemetry.mode"),
     ({"mode": "client"}, "needs listen = \\[\\] and at least one connect endpoint"),
     ({"batch_cycles": 0}, "telemetry.batch_cycles"),
     ({"batch_cycles": 100, "ring_cycles": 150}, "at least twice"),
     ({"congestion": "wait"}, "telemetry.congestion"),
     ({"listne": []}, "unknown key 'telemetry.listne'")],
)  # fmt: skip
def test_bad_tables_name_the_key(table: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        TelemetryConfig.from_table(table)


def test_client_mode_with_a_router_is_valid() -> None:
    cfg = TelemetryConfig(mode="client", listen=(), connect=("tcp/127.0.0.1:7447",))
    assert cfg.mode == "client"


@pytest.mark.parametrize(
    ("ep", "loop"),
    [
        ("tcp/127.0.0.1:1", True),
        ("tcp/localhost:1", True),
        ("tcp/[::1]:1", True),
        ("tcp/[::]:0", False),
        ("tcp/0.0.0.0:1", False),
    ],
)
def test_loopback_detection(ep: str, loop: bool) -> None:
    assert is_loopback(ep) is loop
