"""The station as the loop acts on it: the rig I/O node's e-stop chain and guard, and the power unit's sequence.

Two calls a cycle, each only where the config gives it something to do (:attr:`Station.watched`,
:attr:`Station.sequenced`): :meth:`Station.check` before the control law (an e-stop chain read open trips the
supervisor and asks the power unit off in that cycle, so the write that follows is the null command) and
:meth:`Station.sequence` after the write (the level the power unit's sequence asks for, with the loop closed or
not this cycle). :attr:`Station.changed` tells the rare path that the interlock level or the hydraulics' state
moved; the rare path clears it once it has acted.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hild.daemon.hydraulics import Hydraulics
from hild.daemon.interlocks import Interlock, Interlocks, station_input
from hild.daemon.supervisor import Fault, Supervisor

if TYPE_CHECKING:
    from drivers.base import IODriver
    from hild.daemon.config import HydraulicsConfig, InterlocksConfig

__all__ = ["Station"]


class Station:
    """The e-stop, guard and power unit of one daemon run, on the driver's ``rig_io`` and ``hpu`` samples."""

    __slots__ = (
        "_drv", "_hpu", "_hpu_timeout_ns", "_hyd_state", "_io", "_io_timeout_ns", "_sup", "changed", "hydraulics",
        "interlocks", "level", "sequenced", "watched",
    )  # fmt: skip

    def __init__(
        self, hc: HydraulicsConfig, ic: InterlocksConfig, rate: float, driver: IODriver, supervisor: Supervisor
    ) -> None:
        self.hydraulics = Hydraulics(hc.mode, *hc.cycles(rate))
        self._io_timeout_ns = round(ic.io_timeout * 1e9)
        self.interlocks = Interlocks(ic.estop, ic.guard, self._io_timeout_ns)
        self.level = Interlock.NONE  # this cycle's interlock (the rare path reads it)
        self.changed = False  # the hydraulics' state or the interlock level changed: the rare path acts
        self.watched = self.interlocks.watched  # the I/O node's inputs are acted on
        self.sequenced = self.hydraulics.mode != "always"  # the power unit is the daemon's to switch
        self._drv, self._sup = driver, supervisor
        self._io, self._hpu = driver.measurement.rig_io, driver.measurement.hpu
        self._hpu_timeout_ns = round(hc.status_timeout * 1e9)
        self._hyd_state = self.hydraulics.state

    def check(self, n: int, now_ns: int) -> None:
        """Cycle ``n``'s interlock from the I/O node's newest sample; an open (or unknown) e-stop chain trips."""
        io = self._io
        il = self.interlocks.check(io.valid, io.age_ns, io.estop_closed, io.guard_closed)
        if il is not self.level:
            self.level = il
            self.changed = True
        if il is Interlock.ESTOP:
            reason = self.interlocks.reason
            self._sup.trip(Fault.ESTOP, reason, now_ns)
            self.hydraulics.trip(n, reason)

    def sequence(self, n: int, now_ns: int, controlling: bool) -> None:
        """Cycle ``n``'s step of the power unit's sequence, after the write; its request goes on the bus."""
        hyd, hpu = self.hydraulics, self._hpu
        level = hyd.step(n, hpu.state, hpu.valid and hpu.age_ns <= self._hpu_timeout_ns, controlling)
        if level >= 0:
            self._drv.request_hydraulics(level, now_ns)
        if hyd.state is not self._hyd_state:
            self._hyd_state = hyd.state
            self.changed = True

    def input(self, name: str) -> int:
        """The I/O node's input ``name`` now: 1 closed, 0 open, -1 not known (a program's ``input`` event; rare
        path: :func:`hild.daemon.interlocks.station_input`)."""
        return station_input(name, self._io, self._io_timeout_ns)
