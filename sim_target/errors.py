"""The error tree of the ``sim_target`` package (the plant emulator).

Split by phase like the ``drivers`` tree: set-up (a scenario, a fault or a protocol the emulator cannot run
with), the bus (it cannot be opened) and use (an object used in a state that does not allow it). Each class is
also the builtin it behaves like. Wrapped errors are chained with ``from err``.

Bad *received* frames and bus trouble while running are never errors: ``Emulator.step`` counts them.
"""

from __future__ import annotations


class SimError(Exception):
    """Base of every error raised by ``sim_target``."""


class SimConfigError(SimError, ValueError):
    """The emulator cannot be set up as asked; the message names the key or argument, the value and the limit."""


class FaultSpecError(SimConfigError):
    """A fault (a ``[[faults]]`` table or a ``--fault`` argument) is wrong; the message names the field."""


class SimBusError(SimError, RuntimeError):
    """The CAN bus could not be opened."""


class SimOperationError(SimError, RuntimeError):
    """An emulator object was used in a state that does not allow it (e.g. a thread started twice)."""
