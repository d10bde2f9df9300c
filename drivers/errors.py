"""The error tree of the ``drivers`` package.

Split by phase as python-can does: initialisation (bad config, interface cannot be opened), operation
(the bus failed while in use) and the codec (the DBC is unusable, a value cannot be encoded). Each class is
also the builtin it behaves like, so callers can catch either. OS and python-can errors are wrapped with
``from err``.

Bad *received* frames are never errors: decoding returns a :class:`~drivers.codec.FrameStatus`.
"""

from __future__ import annotations


class DriverError(Exception):
    """Base of every error raised by ``drivers``."""


class DriverInitError(DriverError, RuntimeError):
    """The driver could not be set up (interface missing, channel busy, bus construction failed)."""


class DriverConfigError(DriverInitError, ValueError):
    """A driver configuration value is wrong; the message names the key, the value and the limit."""


class DriverOperationError(DriverError, RuntimeError):
    """The driver was used in a state that does not allow it (e.g. read after close)."""


class CodecError(DriverError):
    """Base of the codec's errors."""


class ProtocolError(CodecError, ValueError):
    """The DBC cannot be used: a message or signal breaks a rule of the protocol or of the fast path."""


class EncodeError(CodecError, ValueError):
    """A value cannot be encoded: it is outside its signal's range or not finite.

    The message names the message, the signal, the value and the limit.
    """

