"""The systemd notify protocol (``sd_notify``), without dependencies.

A service of ``Type=notify`` tells systemd it is ready (``READY=1``), what it is doing (``STATUS=...``),
that it is alive (``WATCHDOG=1``, when the unit sets ``WatchdogSec=``) and that it is stopping
(``STOPPING=1``). Each is one datagram of newline-separated ``KEY=value`` assignments to the AF_UNIX socket
named by ``$NOTIFY_SOCKET``: a path, or an abstract socket name when it starts with ``@``.

The socket is non-blocking: a send never waits, so :meth:`Notifier.watchdog` may be called from the loop. A
failed send is counted in :attr:`Notifier.failures`, never raised. With ``$NOTIFY_SOCKET`` unset (not run by
systemd) every call does nothing and returns ``False``.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping
from types import TracebackType

log = logging.getLogger(__name__)

_WATCHDOG = b"WATCHDOG=1"


def watchdog_interval(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog timeout systemd expects pings within [s], or ``None`` if the watchdog is off.

    From ``$WATCHDOG_USEC``; ``None`` also when ``$WATCHDOG_PID`` is set and names another process (the
    variables were inherited from a parent). Ping at least twice per interval.
    """
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC", "")
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    owner = env.get("WATCHDOG_PID", "")
    if owner:
        try:
            if int(owner) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    return value * 1e-6


def _address(value: str) -> str | bytes | None:
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


class Notifier:
    """Sends notify messages to systemd; silent when not run under it.

    Parameters
    ----------
    env : mapping, optional
        Where ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` are read; ``os.environ`` by default.
    unset_environment : bool
        Remove those variables from ``os.environ`` (when ``env`` is ``os.environ``) so that child processes
        do not notify in this service's name.

    Attributes
    ----------
    enabled : bool
        A socket is configured and open.
    sent, failures : int
        Datagrams sent, and sends that failed (socket gone, queue full: the message is dropped).
    last_error : str
        The last failure, for the status; empty when none.
    watchdog_interval_s : float or None
        See :func:`watchdog_interval`.
    """

    def __init__(self, env: Mapping[str, str] | None = None, *, unset_environment: bool = False) -> None:
        environ = os.environ if env is None else env
        raw = environ.get("NOTIFY_SOCKET", "")
        self.watchdog_interval_s = watchdog_interval(environ)
        self.sent = 0
        self.failures = 0
        self.last_error = ""
        self._sock: socket.socket | None = None
        self._address = _address(raw) if raw else None
        self._next_ping_ns = 0
        interval = self.watchdog_interval_s
        self._half_interval_ns = 0 if interval is None else round(interval * 5e8)
        if raw and self._address is None:
            self._fail(f"NOTIFY_SOCKET {raw!r} is neither a path nor an abstract '@' name")
            log.warning("systemd notify off: %s", self.last_error)
        if self._address is not None:
            try:
                self._sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_NONBLOCK | socket.SOCK_CLOEXEC
                )
            except OSError as err:
                self._fail(f"cannot open a notify socket: {err}")
                log.warning("systemd notify off: %s", self.last_error)
        if unset_environment and environ is os.environ:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def _fail(self, message: str) -> None:
        self.failures += 1
        self.last_error = message

    def send(self, payload: bytes) -> bool:
        """Send one datagram of assignments as is; ``True`` if it went out."""
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.sendto(payload, self._address)  # type: ignore[arg-type]
        except OSError as err:
            self._fail(f"notify send failed: {err}")
            return False
        self.sent += 1
        return True

    def notify(self, **assignments: str | int) -> bool:
        """Send ``KEY=value`` assignments in one datagram, e.g. ``notify(STATUS="homing", READY=1)``.

        Newlines in values are replaced by spaces (they would end the assignment).
        """
        if self._sock is None:
            return False
        text = "\n".join(f"{k}={str(v).replace(chr(10), ' ')}" for k, v in assignments.items())
        return self.send(text.encode())

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``, with a ``STATUS=`` line if given: start-up is complete."""
        return self.notify(READY=1) if status is None else self.notify(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        """``STATUS=text``: one line shown by ``systemctl status``."""
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: the service is shutting down."""
        return self.notify(STOPPING=1) if status is None else self.notify(STOPPING=1, STATUS=status)

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the service is alive. One preencoded datagram, no allocation."""
        return self.send(_WATCHDOG)

    def watchdog_if_due(self, now_ns: int) -> bool:
        """Ping the watchdog if half its interval has passed since the last ping (for calling every cycle).

        ``now_ns`` is the loop's clock (e.g. ``Tick.woke_ns``). Does nothing when the watchdog is off.
        """
        if self._half_interval_ns == 0 or now_ns < self._next_ping_ns:
            return False
        self._next_ping_ns = now_ns + self._half_interval_ns
        return self.watchdog()

    def close(self) -> None:
        """Close the socket (idempotent); later calls do nothing."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
