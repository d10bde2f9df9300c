"""Throwaway network namespaces for tests that run several real processes on a private network.

A namespace made here has only its own loopback, with multicast on and the IPv4 multicast range routed
to it, so python-can's ``udp_multicast`` interface (group :data:`CAN_MULTICAST_GROUP`) connects the
processes started inside it and nothing else: no frame can reach the host's network.

Use the :func:`netns` fixture, or :func:`network_namespace` as a context manager::

    def test_two_processes(netns):
        peer = netns.popen([sys.executable, "peer.py"], stdout=subprocess.PIPE)
        ...
        peer.terminate()
        peer.wait(timeout=10)

Processes the test has not ended when the namespace closes are terminated (then killed) through
their own handles; the namespace is deleted in every case, failures included. Without root, or
without ``ip netns``, the test is skipped with the reason.
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import pytest

log = logging.getLogger(__name__)

#: The only multicast group tests use with ``udp_multicast``, and only inside a namespace.
#: (python-can's default IPv6 group does not work on a loopback interface.)
CAN_MULTICAST_GROUP = "239.74.163.2"

#: Seconds a leftover process gets after SIGTERM before SIGKILL, when the namespace closes.
TERMINATE_GRACE_S = 5.0


def _ip_binary() -> str | None:
    return shutil.which("ip") or next(
        (p for p in ("/usr/sbin/ip", "/sbin/ip", "/usr/bin/ip", "/bin/ip") if os.access(p, os.X_OK)), None
    )


def unavailable_reason() -> str | None:
    """Why network namespaces cannot be made here, or None when they can."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); run as root to include this test"
    ip = _ip_binary()
    if ip is None:
        return "the ip command (iproute2) is not installed"
    probe = subprocess.run([ip, "netns", "list"], capture_output=True, text=True, timeout=30, check=False)
    if probe.returncode != 0:
        return f"ip netns is unavailable: {probe.stderr.strip() or probe.returncode}"
    return None


class NetNamespace:
    """A network namespace made by :func:`network_namespace`; starts processes inside it.

    Parameters
    ----------
    name : str
        The name under ``ip netns``.
    ip : str
        Path of the ``ip`` command.
    """

    def __init__(self, name: str, ip: str) -> None:
        self.name = name
        self._ip = ip
        self._procs: list[subprocess.Popen[Any]] = []

    def command(self, argv: Sequence[str]) -> list[str]:
        """``argv`` wrapped to run inside the namespace (``ip netns exec NAME ...``)."""
        return [self._ip, "netns", "exec", self.name, *argv]

    def popen(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen[Any]:
        """Start ``argv`` inside the namespace; ``kwargs`` go to :class:`subprocess.Popen`.

        ``ip netns exec`` replaces itself with the command, so the handle's pid is the command's:
        ``terminate()``, ``kill()`` and ``wait()`` act on it directly.
        """
        proc: subprocess.Popen[Any] = subprocess.Popen(self.command(argv), **kwargs)
        self._procs.append(proc)
        return proc

    def run(
        self, argv: Sequence[str], timeout_s: float = 30.0, cwd: str | os.PathLike[str] | None = None
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` inside the namespace to completion; raise if it fails (output in the message)."""
        done = subprocess.run(
            self.command(argv), capture_output=True, text=True, timeout=timeout_s, check=False, cwd=cwd
        )
        if done.returncode != 0:
            raise RuntimeError(
                f"{' '.join(argv)} in namespace {self.name} exited {done.returncode}: {done.stderr.strip()}"
            )
        return done

    def end_processes(self) -> None:
        """Terminate, then kill, each process started here that is still running, and reap it."""
        for proc in self._procs:
            if proc.poll() is not None:
                continue
            log.warning("namespace %s: ending leftover process %d", self.name, proc.pid)
            proc.terminate()
            try:
                proc.wait(timeout=TERMINATE_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _ip_checked(ip: str, *args: str) -> None:
    done = subprocess.run([ip, *args], capture_output=True, text=True, timeout=30, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} exited {done.returncode}: {done.stderr.strip()}")


@contextmanager
def network_namespace(prefix: str = "hild-test") -> Iterator[NetNamespace]:
    """Make a uniquely named namespace with a multicast-capable loopback; delete it on exit.

    Skips the calling test (``pytest.skip``) when namespaces cannot be made here.
    """
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    ip = _ip_binary()
    assert ip is not None  # unavailable_reason() checked it
    name = f"{prefix}-{os.getpid()}-{secrets.token_hex(4)}"
    _ip_checked(ip, "netns", "add", name)
    namespace = NetNamespace(name, ip)
    try:
        _ip_checked(ip, "-n", name, "link", "set", "lo", "up")
        _ip_checked(ip, "-n", name, "link", "set", "lo", "multicast", "on")
        _ip_checked(ip, "-n", name, "route", "add", "224.0.0.0/4", "dev", "lo")
        yield namespace
    finally:
        try:
            namespace.end_processes()
        finally:
            _ip_checked(ip, "netns", "delete", name)


@pytest.fixture
def netns() -> Iterator[NetNamespace]:
    """A fresh network namespace for one test (see :func:`network_namespace`)."""
    with network_namespace() as namespace:
        yield namespace
