"""The rig's e-stop chain and guard, read from its I/O node (``RIG_IO``), as the loop acts on them.

``[interlocks] estop = true`` makes the I/O node's ``IO_EStop`` contact the safety chain: a chain reported open,
a frame that is not valid (bad CRC, frozen or jumping counter, the node's own fault) or one older than
``io_timeout`` all count as the chain open, and the loop trips at once (valve null with enable off in the same
cycle, the power unit off, latched: :data:`hild.daemon.supervisor.Fault.ESTOP`). A reset is refused while the
chain is still open. ``guard`` says what an open guard does: ``ignore``, ``refuse_start`` (start, resume,
resume-test, jog and mode refused while it is open) or ``hold`` (a running program holds as well). No clock, no IO: the loop passes the
sample's fields as plain values.
"""

from __future__ import annotations

import math
from enum import IntEnum

__all__ = ["GUARD_ACTIONS", "Interlock", "Interlocks", "station_input"]

GUARD_ACTIONS = ("ignore", "refuse_start", "hold")


class Interlock(IntEnum):
    """What the inputs ask for this cycle, in rising severity."""

    NONE = 0
    GUARD_OPEN = 1  #: per ``guard``: start refused, or a running program held as well
    ESTOP = 2  #: the safety chain open (or not known closed): trip, valve null, hydraulics off, latched


class Interlocks:
    """The e-stop and guard inputs of one daemon run.

    Parameters
    ----------
    estop : bool
        The rig's I/O node carries the e-stop chain.
    guard : str
        One of :data:`GUARD_ACTIONS`.
    timeout_ns : int
        Oldest I/O frame still taken as the chain's state [ns].
    """

    __slots__ = ("_estop", "_guard", "_timeout_ns", "guard", "reason")

    def __init__(self, estop: bool, guard: str, timeout_ns: int) -> None:
        if guard not in GUARD_ACTIONS:
            raise ValueError(f"interlocks.guard = {guard!r}: expected one of {', '.join(GUARD_ACTIONS)}")
        if not (isinstance(timeout_ns, int) and timeout_ns > 0):
            raise ValueError(f"interlocks io timeout = {timeout_ns!r} ns: expected an integer > 0")
        self._estop = bool(estop)
        self._guard = guard != "ignore"
        self.guard = guard
        self._timeout_ns = timeout_ns
        self.reason = ""  # why the last check was not NONE (a constant string: assigning it allocates nothing)

    @property
    def watched(self) -> bool:
        """Any input is acted on (otherwise :meth:`check` always returns NONE)."""
        return self._estop or self._guard

    def check(self, valid: bool, age_ns: int, estop_closed: int, guard_closed: int) -> Interlock:
        """This cycle's interlock from the I/O node's newest sample (its validity, age and contacts)."""
        known = valid and age_ns <= self._timeout_ns
        if self._estop and not (known and estop_closed == 1):
            self.reason = _ESTOP_OPEN if known else _ESTOP_UNKNOWN
            return Interlock.ESTOP
        if self._guard and not (known and guard_closed == 1):
            self.reason = _GUARD_OPEN if known else _GUARD_UNKNOWN
            return Interlock.GUARD_OPEN
        return Interlock.NONE

    def refuses_motion(self, level: Interlock) -> str | None:
        """Why a start, resume or jog is refused at ``level`` (None if it is not)."""
        if level is Interlock.ESTOP:
            return f"e-stop: {self.reason}"
        if level is Interlock.GUARD_OPEN:
            return f"guard: {self.reason} (interlocks.guard = {self.guard!r})"
        return None

    def holds(self, level: Interlock) -> bool:
        """A running program must hold (``guard = "hold"`` and the guard open)."""
        return level is Interlock.GUARD_OPEN and self.guard == "hold"

_ESTOP_OPEN = "the e-stop chain is open (RIG_IO IO_EStop = 0)"
_ESTOP_UNKNOWN = "the e-stop chain is not known closed (no valid, fresh RIG_IO frame)"
_GUARD_OPEN = "the guard is open (RIG_IO IO_Guard = 0)"
_GUARD_UNKNOWN = "the guard is not known closed (no valid, fresh RIG_IO frame)"


#: Each input a program's ``input`` event watches (:data:`hild.model.segments.STATION_INPUTS`): the I/O node's
#: sample field it is read from, and the bit of it (-1: the field is the contact itself).
_INPUT_FIELDS = {
    "estop": ("estop_closed", -1), "guard": ("guard_closed", -1), "hpu_ready": ("hpu_ready", -1),
    "spare0": ("spare", 0), "spare1": ("spare", 1), "spare2": ("spare", 2), "spare3": ("spare", 3),
}  # fmt: skip


def station_input(name: str, io: object, timeout_ns: int) -> int:
    """The state of the rig I/O node's input ``name`` in its newest sample ``io`` (the driver's ``rig_io``):
    1 closed, 0 open, -1 not known (no valid frame, one older than ``timeout_ns``, the node's own fault, or a
    name that is not an input). Rare path only (a program's ``input`` event, once per measured cycle)."""
    field = _INPUT_FIELDS.get(name)
    if field is None or not getattr(io, "valid", False) or not getattr(io, "age_ns", timeout_ns + 1) <= timeout_ns:
        return -1
    if getattr(io, "sensor", 0) != 0:  # IO_Status SENSOR_FAULT: the inputs are not usable
        return -1
    value = getattr(io, field[0], None)
    if not isinstance(value, int | float) or not math.isfinite(value):
        return -1
    v = int(value)
    return (v >> field[1]) & 1 if field[1] >= 0 else int(v == 1)
