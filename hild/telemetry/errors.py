"""Errors of the telemetry package (a branch of :class:`hild.errors.HildError`)."""

from __future__ import annotations

from hild.errors import HildError


class TelemetryError(HildError):
    """Base of every error raised by :mod:`hild.telemetry`."""


class SchemaError(TelemetryError, ValueError):
    """A telemetry batch cannot be decoded: bad magic, another schema version or id, or a bad length.

    The message names the field, the value found and the value expected.
    """


class TransportError(TelemetryError, ConnectionError):
    """The Zenoh session could not be opened or a key expression could not be declared."""


class ViewerError(TelemetryError, RuntimeError):
    """Rerun could not be set up (sink, viewer, file) or a recording could not be written."""


class MessageError(TelemetryError, ValueError):
    """A message received over Zenoh (batch, event, status, query reply) fails a check and is dropped.

    ``cause`` is one of the fixed kinds of :class:`hild.telemetry.guard.Cause`; the message names the field,
    the value found (clipped) and the limit.
    """

    def __init__(self, cause: str, message: str) -> None:
        super().__init__(message)
        self.cause = cause
