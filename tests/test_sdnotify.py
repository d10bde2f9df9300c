"""systemd notify protocol against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from hild.host.sdnotify import Notifier, watchdog_interval


@pytest.fixture
def systemd(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """A bound datagram socket playing systemd's notify socket; yields it and its path."""
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield sock, path
    sock.close()


def _recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


def test_lifecycle_messages_arrive_as_datagrams(systemd: tuple[socket.socket, str]) -> None:
    sock, path = systemd
    with Notifier({"NOTIFY_SOCKET": path}) as n:
        assert n.enabled
        assert n.ready()
        assert _recv(sock) == "READY=1"
        assert n.ready("running at 1 kHz")
        assert _recv(sock) == "READY=1\nSTATUS=running at 1 kHz"
        assert n.status("fault latched:\nposition limit")
        assert _recv(sock) == "STATUS=fault latched: position limit"  # a newline would end the assignment
        assert n.watchdog()
        assert _recv(sock) == "WATCHDOG=1"
        assert n.stopping("valve nulled")
        assert _recv(sock) == "STOPPING=1\nSTATUS=valve nulled"
        assert n.notify(EXTEND_TIMEOUT_USEC=5_000_000)
        assert _recv(sock) == "EXTEND_TIMEOUT_USEC=5000000"
        assert (n.sent, n.failures, n.last_error) == (6, 0, "")
    assert not n.enabled and not n.watchdog()


def test_abstract_socket_name() -> None:
    name = f"hild-test-{os.getpid()}-{time.monotonic_ns()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert _recv(sock) == "READY=1"
    finally:
        sock.close()


def test_silent_without_notify_socket() -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.stopping() and not n.watchdog_if_due(0)
    assert (n.sent, n.failures, n.last_error) == (0, 0, "")


def test_bad_address_and_vanished_systemd_are_counted_not_raised(
    systemd: tuple[socket.socket, str],
) -> None:
    bad = Notifier({"NOTIFY_SOCKET": "relative/path"})
    assert not bad.enabled and bad.failures == 1 and "relative/path" in bad.last_error
    sock, path = systemd
    n = Notifier({"NOTIFY_SOCKET": path})
    sock.close()
    os.unlink(path)
    assert not n.watchdog()
    assert n.failures == 1 and "No such file" in n.last_error


def test_full_queue_never_blocks_the_sender(systemd: tuple[socket.socket, str]) -> None:
    _, path = systemd  # nobody reads: the receive queue fills up
    n = Notifier({"NOTIFY_SOCKET": path})
    t0 = time.monotonic()
    for _ in range(2000):
        n.watchdog()
    assert time.monotonic() - t0 < 1.0
    assert n.sent > 0 and n.failures > 0 and n.sent + n.failures == 2000
    assert "Resource temporarily unavailable" in n.last_error or "No buffer" in n.last_error


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "2000000"}, 2.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "4242"}, 2.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "x"}, None),
    ],
)
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    assert watchdog_interval(env, pid=4242) == expected


def test_watchdog_if_due_pings_at_half_the_interval(systemd: tuple[socket.socket, str]) -> None:
    sock, path = systemd
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
    n = Notifier(env)
    assert n.watchdog_interval_s == 1.0
    sent = [now for now in range(0, 2_000_000_000, 1_000_000) if n.watchdog_if_due(now)]
    assert sent == [0, 500_000_000, 1_000_000_000, 1_500_000_000]
    assert [_recv(sock) for _ in sent] == ["WATCHDOG=1"] * 4
    off = Notifier({"NOTIFY_SOCKET": path})
    assert not off.watchdog_if_due(10**12) and off.sent == 0


def test_unset_environment(monkeypatch: pytest.MonkeyPatch, systemd: tuple[socket.socket, str]) -> None:
    sock, path = systemd
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    n = Notifier(unset_environment=True)
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
    assert n.enabled and n.watchdog_interval_s == 1.0 and n.ready()
    assert _recv(sock) == "READY=1"
