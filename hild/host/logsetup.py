"""Logging set-up of the hild commands, in one place: a plain format on a terminal, priorities for the journal.

Under systemd with ``StandardError=journal`` the service manager sets ``JOURNAL_STREAM`` to the device and inode
of the stream it connected. When the log stream is that stream, every line starts with its syslog priority in
sd-daemon style (``<3>`` error, ``<4>`` warning, ``<6>`` info, ``<7>`` debug; ``<2>`` critical) and the
timestamp is left to the journal, so ``journalctl -u hild -p err`` shows the faults. Every line of a
multi-line record (a traceback) carries the prefix, since the journal stores each line as its own entry.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import TextIO

PLAIN_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
JOURNAL_FORMAT = "%(levelname)s %(name)s: %(message)s"


def syslog_priority(levelno: int) -> int:
    """The syslog priority of a logging level (levels between the named ones take the lower one's)."""
    if levelno >= logging.CRITICAL:
        return 2
    if levelno >= logging.ERROR:
        return 3
    if levelno >= logging.WARNING:
        return 4
    if levelno >= logging.INFO:
        return 6
    return 7


class JournalFormatter(logging.Formatter):
    """Each line of a record prefixed with ``<N>``, its syslog priority."""

    def __init__(self) -> None:
        super().__init__(JOURNAL_FORMAT)

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).split("\n"))


def is_journal_stream(stream: TextIO, environ: Mapping[str, str]) -> bool:
    """True if ``JOURNAL_STREAM`` names ``stream`` (``device:inode``), as sd-daemon(3) says to check."""
    value = environ.get("JOURNAL_STREAM", "")
    device, sep, inode = value.partition(":")
    if not sep or not device.isdigit() or not inode.isdigit():
        return False
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):  # no file descriptor behind it (a test's StringIO)
        return False
    return (st.st_dev, st.st_ino) == (int(device), int(inode))


def configure_logging(
    level: int | str, stream: TextIO | None = None, environ: Mapping[str, str] | None = None
) -> logging.Handler:
    """Log to ``stream`` (default stderr) at ``level``, with priority prefixes when it is the journal's stream.

    Like :func:`logging.basicConfig`, it leaves a root logger that already has handlers alone (the handler is
    returned either way)."""
    stream = sys.stderr if stream is None else stream
    handler = logging.StreamHandler(stream)
    journal = is_journal_stream(stream, os.environ if environ is None else environ)
    handler.setFormatter(JournalFormatter() if journal else logging.Formatter(PLAIN_FORMAT))
    logging.basicConfig(level=level, handlers=[handler])
    return handler
