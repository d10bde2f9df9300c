"""The control socket is bound before any bus is opened: a second daemon on a live socket exits 2 (ConfigError)
without touching the bus, so nothing of it reaches the running daemon's stream."""

from __future__ import annotations

from pathlib import Path

import pytest

from hild.app import startup
from hild.daemon.commands import Mailbox
from hild.daemon.ctlsocket import ControlPlane, ControlSocket
from hild.errors import ConfigError
from tests.daemon_support import sim_config


def test_a_live_socket_is_refused_before_the_bus_is_opened(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "rig.sock"
    live = ControlSocket(path, ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "READY")).start()
    opened: list[str] = []

    def open_driver(cfg: object) -> object:
        opened.append("bus")
        raise RuntimeError("the bus was opened")

    monkeypatch.setattr(startup.runtime, "open_driver", open_driver)
    try:
        with pytest.raises(ConfigError, match="another daemon is serving it"), startup.open_daemon(
            sim_config(), ctl_socket=path, install_signals=False
        ):
            pass
    finally:
        live.close()
    assert opened == []
