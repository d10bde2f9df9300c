"""The loop's side of the ``[[detectors]]``: the bank checked every cycle, and the action each one takes.

:class:`DetectorActions` is built once by the daemon when its config lists detectors (none: the loop tests one
attribute a cycle and nothing else runs). Per cycle (:meth:`DetectorActions.cycle`, after the supervisor has
shaped the command and before it is written, in every state) it checks the bank (:mod:`hild.daemon.detectors`)
on the values the supervisor checks: a sample rejected as implausible by its rejected value, the velocity from
the last cycle's position through a first-order low-pass (``[safety] velocity_filter``), the following error while the controller follows a reference (0 otherwise), the
command about to be written. From the first cycle both sensors have given a sample: before that there is no
measured value to check (the supervisor is in INIT, the valve null).

* ``interlock`` / ``hydraulics_off``: the supervisor trips in that cycle (``DETECTOR_INTERLOCK`` /
  ``DETECTOR_HYDRAULICS_OFF``, the detector's reason latched) and the loop writes the valve null with enable off
  in that very cycle; ``hydraulics_off`` also asks the power unit off (:meth:`hild.daemon.hydraulics.Hydraulics.trip`).
* ``hold`` / ``stop``: the rare path (after the write) holds the program (:meth:`Motion.hold`) or stops it to its
  home (:meth:`Motion.stop`) as the operator's commands do, once the amplifier is armed; a program already going
  home goes on (stopping is the more severe action), a held one stops on a ``stop`` detector.
* every trip and clear is an event (``detector``: the detector, its signal, value, bound, action, cycle).

The rare path is woken through :attr:`Motion.due` (the flag the loop already tests): a detector's action is the
motion's business, and its events go out on the same call. While a detector of ``hold`` or worse is tripped,
``start`` and ``resume`` are refused naming it, and ``reset`` (which resets the bank, with the supervisor's reset
in FAULT) is taken in every state but STOPPED (:func:`hild.daemon.commands.decide`).
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

from hild.daemon.commands import Command, OpState, decide
from hild.daemon.detectors import Action, DetectorBank
from hild.daemon.motion import Phase
from hild.daemon.supervisor import Fault, State

if TYPE_CHECKING:
    from hild.daemon.loop import Daemon

log = logging.getLogger(__name__)

_HOLD, _STOP, _INTERLOCK, _HYDRAULICS_OFF = Action.HOLD, Action.STOP, Action.INTERLOCK, Action.HYDRAULICS_OFF
_RUN, _HELD = Phase.RUN, Phase.HOLD
_LATCHED = (State.FAULT, State.STOPPED)


class DetectorActions:
    """The bank of ``daemon``'s config and what its trips do (built once; :meth:`cycle` once a cycle)."""

    def __init__(self, daemon: Daemon) -> None:
        self.d = daemon
        self.bank = DetectorBank.of(daemon.cfg.detectors)
        self._check = self.bank.check
        self.sup = daemon.supervisor
        #: asks the power unit off (``hydraulics_off``; its request follows this cycle's write; nothing with
        #: ``[hydraulics] mode = "always"``)
        self.hydraulics_off = daemon.hydraulics.trip
        self.motion = daemon.motion
        self.motion.cyclic.tripped = self.bank.tripped  # a program's `detector` events
        m = daemon.driver.measurement
        self._pos = m.position
        self._pres = m.pressure
        self.rate = 1.0 / daemon.period_s
        tau = daemon.cfg.safety.velocity_filter
        #: the velocity's low-pass gain per cycle (1: unfiltered), exact for a first order lag of ``tau``
        self.alpha = -math.expm1(-daemon.period_s / tau) if tau > 0.0 else 1.0
        self.live = False  # both sensors gave a sample: from then on every cycle is checked
        self.y_prev = math.nan
        self.v = 0.0  # the filtered velocity [m/s]
        self.act = Action.NONE  # the last cycle's action
        self.pending = False  # the rare path has events to tell or an action to take

    # -- per cycle (hot) ----------------------------------------------------------------------------------------
    def cycle(self, n: int, y: float, p1: float, p2: float, yd: float, u: float, now_ns: int) -> bool:
        """Check cycle ``n`` (``y``, ``p1``, ``p2`` as read; ``yd`` the reference, NaN when nothing follows one;
        ``u`` the shaped command); True when the valve must get null with enable off in this cycle."""
        pos, pres = self._pos, self._pres
        if not self.live:
            if not (pos.has_sample and pres.has_sample):
                return False
            self.live = True
            self.y_prev = pos.y_rejected if pos.implausible else y
        if pos.implausible:
            y = pos.y_rejected
        if pres.implausible:
            p1 = pres.p1_rejected
            p2 = pres.p2_rejected
        v = self.v + ((y - self.y_prev) * self.rate - self.v) * self.alpha
        self.v = v if v == v else 0.0  # a NaN is checked this cycle (fails safe); the filter starts again at rest
        self.y_prev = y
        act = self._check(n, y, p1 - p2, p1, p2, yd - y if yd == yd else 0.0, v, u)
        self.act = act
        if self.bank.events:
            self.pending = True
            self.motion.due = True
        if act < _HOLD:
            return False
        if act >= _INTERLOCK:
            sup = self.sup
            if sup.state not in _LATCHED:  # a trip: formatted once, the cycles after find it latched
                bank = self.bank
                reason = bank.reason(bank.worst)
                if act is _INTERLOCK:
                    sup.trip(Fault.DETECTOR_INTERLOCK, reason, now_ns)
                else:
                    sup.trip(Fault.DETECTOR_HYDRAULICS_OFF, reason, now_ns)
                    self.hydraulics_off(n, reason)
            return True
        phase = self.motion.phase
        if phase is _RUN or (phase is _HELD and act is _STOP):  # not yet done: the rare path does it
            self.pending = True
            self.motion.due = True
        return False

    # -- rare path ------------------------------------------------------------------------------------------
    def service(self, now_ns: int) -> None:
        """The events of the last check told, and a ``hold`` or ``stop`` carried out (once the amplifier is armed)."""
        self.pending = False
        op = self.d.operator
        for ev in self.bank.take_events():
            (log.warning if ev.tripped else log.info)("%s (cycle %d)", ev.reason, ev.cycle)
            op.event(
                "detector",
                ev.reason,
                detector=ev.name,
                signal=ev.signal,
                unit=ev.unit,
                value=_json_number(ev.value),
                bound=_json_number(ev.bound),
                action=ev.action.name.lower(),
                tripped=ev.tripped,
                cycle=ev.cycle,
                state=op.op_state().value,
            )
        if self.bank.dropped:
            log.warning("%d detector events dropped (more than the bank keeps between rare paths)", self.bank.dropped)
            self.bank.dropped = 0
        act, motion = self.act, self.motion
        if act < _HOLD or act >= _INTERLOCK or self.sup.state is not State.ACTIVE or not motion.controlling:
            return
        t = motion.t_next(now_ns)
        name = self.bank.name(self.bank.worst)
        if act is _STOP and motion.phase in (_RUN, _HELD):
            motion.stop(None, t, f"detector {name!r}")
            op.event("program", f"detector {name!r} (stop): stopping, going home", detector=name, state="STOPPING")
        elif act is _HOLD and motion.phase is _RUN:
            motion.hold(None, t)
            op.event("program", f"detector {name!r} (hold): program held", detector=name, state="HELD")

    def decide(self, command: Command, state: OpState) -> str | None:
        """The table's cell, with what a tripped detector changes (:func:`hild.daemon.commands.decide`)."""
        standing = self.bank.tripped_at_least(_HOLD)
        return decide(
            command,
            state,
            standing=f"{standing[0][0]!r} ({standing[0][1]})" if standing else "",
            tripped=bool(self.bank.tripped()),
        )

    def reset(self) -> list[str]:
        """An operator's reset: the bank cleared; the names of the detectors that were tripped."""
        names = self.bank.tripped()
        self.bank.reset()
        self.act = Action.NONE
        return names

    def status(self) -> list[str]:
        return self.bank.tripped()


def _json_number(x: float) -> float | None:
    """A value for a JSON event: None for one that is not a finite number (the reason text says which)."""
    return x if math.isfinite(x) else None
