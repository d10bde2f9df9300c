"""Hydraulic power as part of the station: the sequence of the power unit's levels, with the loop closed first.

A servo-hydraulic test controller never has pressure on with the loop open: the loop closes holding the measured
position, then the power unit is asked for low pressure, then (after a dwell) high; on the way down high goes to
low, dwells, then off, and the loop opens only once the unit says it is off. :class:`Hydraulics` is that
sequence as a pure state machine, stepped once per cycle by the loop with what the power unit reports (its
``HPU_STATUS`` state and whether that frame is fresh) and whether the loop holds closed; it returns the level to
request (``HPU_REQUEST``) and says whether the loop must be closed and what may move. No clock, no IO: time is
the cycle index, bounds are cycles computed once from ``[hydraulics]`` and the loop rate.

Modes (``[hydraulics] mode``):

``always``
    The supply is on whenever the daemon runs (the embedded simulation, a rig whose pump is not the daemon's
    business): the sequence is HIGH from the start, ``hydraulics`` commands are refused, nothing is requested.
``manual``
    The power unit is switched by hand: ``hydraulics on`` is the operator saying pressure is up; from then on the
    loop holds closed. ``off`` opens it (valve null, enable off) for the operator to switch the unit off. No
    request is sent.
``managed``
    The daemon sequences the unit over the bus as described above, each transition bounded by
    ``transition_timeout``; a unit that reports a fault, goes stale, or loses pressure it was not asked to lose
    ends in FAULT (the loop trips: valve null, latched).
"""

from __future__ import annotations

from enum import IntEnum

from drivers.states import HpuLevel
from drivers.states import HpuState as UnitState

__all__ = ["HYDRAULICS_MODES", "Hyd", "Hydraulics", "UnitState"]

HYDRAULICS_MODES = ("always", "manual", "managed")


class Hyd(IntEnum):
    """Where the sequence is. The loop holds closed in every state but OFF and FAULT."""

    OFF = 0  #: no pressure asked for: valve null, enable off, nothing can move
    CLOSING = 1  #: the loop closes on the measured position before any pressure is asked for
    TO_LOW = 2  #: low pressure requested, not yet reported
    LOW = 3  #: low pressure: holding, jog (specimen installation); no program
    TO_HIGH = 4  #: high pressure requested, not yet reported
    HIGH = 5  #: high pressure: holding, jog, programs
    TO_OFF = 6  #: on the way down (high -> low for the dwell -> off), the loop still closed
    FAULT = 7  #: the unit failed, went stale or timed out: the loop trips


# The members Hydraulics.step compares with every cycle, bound once: reading one off its enum class goes through
# the metaclass's __getattr__ hook (~100 ns a read on CPython 3.11), a module global costs ~15 ns.
_OFF, _CLOSING, _TO_LOW, _LOW, _TO_HIGH, _HIGH, _TO_OFF, _FAULT = (
    Hyd.OFF, Hyd.CLOSING, Hyd.TO_LOW, Hyd.LOW, Hyd.TO_HIGH, Hyd.HIGH, Hyd.TO_OFF, Hyd.FAULT
)
_UNIT_OFF, _UNIT_LOW, _UNIT_HIGH, _UNIT_FAULT = UnitState.OFF, UnitState.LOW, UnitState.HIGH, UnitState.FAULT

#: Levels of ``HPU_REQUEST.HPUREQ_Level`` (:class:`drivers.states.HpuLevel`); NO_REQUEST: this mode sends none.
OFF_LEVEL, LOW_LEVEL, HIGH_LEVEL, NO_REQUEST = int(HpuLevel.OFF), int(HpuLevel.LOW), int(HpuLevel.HIGH), -1
_PENDING = (Hyd.CLOSING, Hyd.TO_LOW, Hyd.TO_HIGH, Hyd.TO_OFF)


class Hydraulics:
    """The power unit's sequence for one daemon run.

    Parameters
    ----------
    mode : str
        One of :data:`HYDRAULICS_MODES`.
    low_dwell_cycles : int
        Cycles at low pressure before high is asked for (on the way up and on the way down).
    timeout_cycles : int
        Cycles a transition may take (the loop closing, the unit reaching a level, the unit going off).
    """

    __slots__ = (
        "_dwell",
        "_low_since",
        "_since",
        "_target",
        "_timeout",
        "fault_reason",
        "level",
        "mode",
        "state",
    )

    def __init__(self, mode: str, low_dwell_cycles: int, timeout_cycles: int) -> None:
        if mode not in HYDRAULICS_MODES:
            raise ValueError(f"hydraulics.mode = {mode!r}: expected one of {', '.join(HYDRAULICS_MODES)}")
        if not (isinstance(low_dwell_cycles, int) and low_dwell_cycles >= 0):
            raise ValueError(f"hydraulics low dwell = {low_dwell_cycles!r} cycles: expected an integer >= 0")
        if not (isinstance(timeout_cycles, int) and timeout_cycles >= 1):
            raise ValueError(f"hydraulics timeout = {timeout_cycles!r} cycles: expected an integer >= 1")
        self.mode = mode
        self._dwell = low_dwell_cycles
        self._timeout = timeout_cycles
        self.state = Hyd.HIGH if mode == "always" else Hyd.OFF
        self.level = NO_REQUEST if mode != "managed" else OFF_LEVEL
        self._target = Hyd.HIGH if mode == "always" else Hyd.OFF
        self._since = 0  # cycle the current state began
        self._low_since = -1  # cycle low pressure was reached (the dwell's start)
        self.fault_reason = ""

    # -- what the loop asks ----------------------------------------------------------------------------------
    @property
    def closed_loop(self) -> bool:
        """The loop must hold closed (every state with pressure on, or on its way). Never in ``always``: there
        the supply is not the daemon's, and READY keeps the valve null with the loop open, as it always did."""
        return self.mode != "always" and self.state not in (Hyd.OFF, Hyd.FAULT)

    @property
    def may_jog(self) -> bool:
        """A jog may move the holding setpoint: low or high pressure, reached (not on the way up or down)."""
        return self.state in (Hyd.LOW, Hyd.HIGH)

    @property
    def may_run(self) -> bool:
        """A program may start or resume: high pressure."""
        return self.state is Hyd.HIGH

    # -- the operator's commands (rare path); None if accepted, else why not -------------------------------
    def on(self, n: int) -> str | None:
        """Up to high pressure (through low)."""
        return self._up(n, Hyd.HIGH)

    def low(self, n: int) -> str | None:
        """To low pressure: up from off, or down from high."""
        if self.mode == "managed" and self.state in (Hyd.HIGH, Hyd.TO_HIGH):
            self._target = Hyd.LOW
            self._go(Hyd.TO_LOW, n, LOW_LEVEL)
            return None
        if self.mode == "manual" and self.state is not Hyd.OFF:
            return "hydraulics.mode = 'manual': low and high are set at the power unit"
        return self._up(n, Hyd.LOW)

    def high(self, n: int) -> str | None:
        """To high pressure: up from off (through low), or from low after its dwell."""
        if self.mode == "managed" and self.state in (Hyd.CLOSING, Hyd.TO_LOW, Hyd.LOW) and self._target is Hyd.LOW:
            self._target = Hyd.HIGH  # on from low when its dwell is over (step)
            return None
        return self._up(n, Hyd.HIGH)

    def off(self, n: int) -> str | None:
        """Down in order; the loop opens once the unit is off."""
        if self.mode == "always":
            return _ALWAYS
        if self.state in (Hyd.OFF, Hyd.FAULT):
            return f"hydraulics are already {self.state.name.lower()}"
        self._target = Hyd.OFF
        if self.mode == "manual" or self.state is Hyd.CLOSING:
            self._go(Hyd.OFF, n, self.level)
            return None
        # from low (or on the way up to it: below it) straight down; from high (or on the way down from it) through
        # low for the dwell once the unit reports low
        at_low = self.state is Hyd.LOW or (self.state is Hyd.TO_LOW and self._low_since < 0)
        self._low_since = n if at_low else -1
        self._go(Hyd.TO_OFF, n, OFF_LEVEL if at_low and self._dwell == 0 else LOW_LEVEL)
        return None

    def trip(self, n: int, reason: str) -> None:
        """The loop tripped (a fault elsewhere, e-stop): pressure off at once, no order."""
        if self.mode == "always":
            return
        self._fault(n, reason)

    def reset(self, n: int) -> str | None:
        """After a fault: back to OFF (pressure stays off until ``on``)."""
        if self.state is not Hyd.FAULT:
            return None
        self.fault_reason = ""
        self._target = Hyd.OFF
        self._go(Hyd.OFF, n, OFF_LEVEL if self.mode == "managed" else NO_REQUEST)
        return None

    # -- the cycle -------------------------------------------------------------------------------------------
    def step(self, n: int, unit: int, fresh: bool, loop_closed: bool) -> int:
        """Advance at cycle ``n`` with the unit's reported state (ignored unless managed), whether its frame is
        fresh, and whether the loop holds closed now; returns the level to request (:data:`NO_REQUEST`: none)."""
        state = self.state
        if self.mode != "managed":
            if state is _CLOSING and loop_closed:
                self._go(self._target, n, NO_REQUEST)
            elif state is _CLOSING and n - self._since >= self._timeout:
                self._fault(n, f"the loop did not close within {self._timeout} cycles")
            return self.level
        if state is _OFF or state is _FAULT:
            return self.level
        if not fresh:
            self._fault(n, "the power unit's status is stale")
            return self.level
        if unit == _UNIT_FAULT:
            self._fault(n, "the power unit reports a fault")
            return self.level
        if state is _CLOSING:
            if loop_closed:
                self._low_since = -1  # on the way up: low not reached (off from here goes straight down)
                self._go(_TO_LOW, n, LOW_LEVEL)
        elif state is _TO_LOW:
            if unit == _UNIT_LOW:
                self._low_since = n
                self._go(_LOW, n, LOW_LEVEL)
        elif state is _LOW:
            if unit != _UNIT_LOW:
                self._fault(n, f"low pressure lost: the power unit reports {_name(unit)}")
            elif self._target is _HIGH and n - self._low_since >= self._dwell and loop_closed:
                self._go(_TO_HIGH, n, HIGH_LEVEL)  # never up with the loop open (a trip left it at low)
        elif state is _TO_HIGH:
            if unit == _UNIT_HIGH:
                self._go(_HIGH, n, HIGH_LEVEL)
        elif state is _HIGH:
            if unit != _UNIT_HIGH:
                self._fault(n, f"high pressure lost: the power unit reports {_name(unit)}")
        elif state is _TO_OFF:
            if self.level == LOW_LEVEL:
                if self._low_since < 0 and unit == _UNIT_LOW:
                    self._low_since = n
                if self._low_since >= 0 and n - self._low_since >= self._dwell:
                    self.level = OFF_LEVEL
            elif unit == _UNIT_OFF:
                self._go(_OFF, n, OFF_LEVEL)
                return self.level
        if self.state in _PENDING and n - self._since >= self._timeout:
            took = f"{self.state.name} took longer than {self._timeout} cycles"
            self._fault(n, f"{took} (the unit reports {_name(unit)})")
        return self.level

    def status(self) -> dict[str, object]:
        """Plain data for the status reply (rare path)."""
        return {"mode": self.mode, "state": self.state.name, "level": self.level, "fault": self.fault_reason}

    # -- internals -------------------------------------------------------------------------------------------
    def _up(self, n: int, target: Hyd) -> str | None:
        if self.mode == "always":
            return _ALWAYS
        if self.state is Hyd.FAULT:
            return f"hydraulics faulted ({self.fault_reason}): reset first"
        if self.state is not Hyd.OFF:
            if self.state is target or (self._target is target and self.state in _PENDING):
                return f"hydraulics are already {'at' if self.state is target else 'going to'} {target.name.lower()}"
            return f"hydraulics are {self.state.name.lower()}: say off first, or low/high"
        self._target = Hyd.HIGH if self.mode == "manual" else target
        self._go(Hyd.CLOSING, n, self.level)
        return None

    def _go(self, state: Hyd, n: int, level: int) -> None:
        self.state = state
        self._since = n
        self.level = level

    def _fault(self, n: int, reason: str) -> None:
        self.fault_reason = reason
        self._target = Hyd.OFF
        self._go(Hyd.FAULT, n, OFF_LEVEL if self.mode == "managed" else NO_REQUEST)


_ALWAYS = "hydraulics.mode = 'always': the supply is not switched by this daemon"


def _name(unit: int) -> str:
    try:
        return UnitState(unit).name
    except ValueError:
        return f"state {unit}"
