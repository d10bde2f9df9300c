"""Limit detectors with graded actions: the ``[[detectors]]`` of a daemon config as a bank checked once a cycle.

Pure, like the supervisor: no clock, IO or logging; the cycle index is passed in. :class:`DetectorBank` is built
once from the config (:meth:`DetectorBank.of`) and preallocates everything; :meth:`DetectorBank.check` takes the
cycle's measured values as plain floats and returns the most severe :class:`Action` due this cycle (``NONE``
when nothing is), with the detector that asks for it in :attr:`DetectorBank.worst`. Per detector:

* **beyond** its bounds is ``value < lower`` or ``value > upper`` (a bound equal to the value is inside), and a
  value that is not a number (NaN) is beyond every detector on its signal: a detector fails safe;
* **persistence** N: it trips on the N-th check in a row beyond (N = 1: the first); one check inside starts the
  count again. The loop checks once a cycle, so this is N cycles;
* once tripped it asks for its action on every check until it clears (level, not edge: a latched ``hold`` keeps
  a program from running again until the reset);
* **latched** (the default): it stays tripped until :meth:`DetectorBank.reset`; after a reset a value still
  beyond trips it again after N more checks;
* **unlatched**: it clears on the first check back inside its bounds by ``hysteresis`` (``lower + hysteresis <=
  value <= upper - hysteresis``; 0: as soon as it is inside), so a value hovering at a bound does not make it
  chatter, and may trip again later.

Each trip and each clear leaves a :class:`DetectorEvent` (which detector, the value, the bound, the cycle) in
:attr:`DetectorBank.events`, made on that rare path only; the loop takes them with :meth:`take_events` after the
cycle's command is sent. At most :data:`MAX_PENDING` wait; more are counted in :attr:`DetectorBank.dropped`.
:meth:`DetectorBank.reason` of :attr:`~DetectorBank.worst` is the text of a fault the loop latches for it.

The actions, in rising severity (:class:`Action`): ``INDICATE`` (an event only), ``HOLD`` (the program holds:
the reference freezes, the loop keeps controlling), ``STOP`` (the program stops to its home), ``INTERLOCK``
(valve null, a latched fault, ``Fault.DETECTOR_INTERLOCK``), ``HYDRAULICS_OFF`` (the interlock, and the power
unit asked to go off, ``Fault.DETECTOR_HYDRAULICS_OFF``). Detectors only add actions: the fixed trips of
``[safety]`` are checked by the supervisor whatever the detectors say, as the last line.

In the loop (``hild.daemon.loop``): the bank is built once (``DetectorBank.of(cfg.detectors)``) and checked every
cycle in every state, after the supervisor has shaped the cycle's command and before it is written, on the
values the supervisor checks (a sample rejected as implausible is checked by its rejected value)::

    act = det.check(n, y, p1 - p2, p1, p2, yd - y if controlling else 0.0, (y - y_prev) * rate, u)
    if act >= Action.INTERLOCK:  # this cycle: the valve never gets u
        sup.trip(Fault.DETECTOR_INTERLOCK if act is Action.INTERLOCK else Fault.DETECTOR_HYDRAULICS_OFF,
                 det.reason(det.worst), c0)
        u, enable = 0.0, False

``INDICATE`` is its events alone; ``HOLD`` and ``STOP`` act on the rare path after the write as an operator's
``hold`` and ``stop`` do, and while they stand a ``start`` or ``resume`` is refused naming the detector;
``HYDRAULICS_OFF`` also asks the power unit to go off. An operator's reset resets the bank with the supervisor.
The loop does all this through :class:`hild.daemon.detector_actions.DetectorActions` (``Daemon.ACTS_ON_DETECTORS``
says so; a loop without it would have a config with detectors refused at start).

Cost: while every detector is quiet (none counting or tripped), a check compares each signal once with the
band inside every detector on it and returns; only a cycle with a value beyond some band, or a detector
counting or tripped, walks the detectors (``benchmarks/bench_detectors.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

from hild.daemon.config import DETECTOR_SIGNALS, SIGNAL_UNITS, DetectorConfig

__all__ = ["MAX_PENDING", "SIGNALS", "Action", "DetectorBank", "DetectorEvent"]

#: The signals :meth:`DetectorBank.check` takes, in the order of its arguments (``force`` has no channel yet).
SIGNALS: tuple[str, ...] = tuple(s for s in DETECTOR_SIGNALS if s != "force")
#: Most events that wait for :meth:`DetectorBank.take_events`; the loop takes them every cycle that has any.
MAX_PENDING = 256

_INF = math.inf


class Action(IntEnum):
    """What a tripped detector asks for, in rising severity (a larger value is more severe)."""

    NONE = 0
    INDICATE = 1
    HOLD = 2
    STOP = 3
    INTERLOCK = 4
    HYDRAULICS_OFF = 5


_NONE = Action.NONE


@dataclass(frozen=True)
class DetectorEvent:
    """A detector tripped (``tripped``) or cleared, at ``cycle``, on ``value`` against ``bound`` (the bound it
    crossed; for a clear the level it came back to; NaN for a value that is not a number)."""

    cycle: int
    index: int
    name: str
    signal: str
    unit: str
    value: float
    bound: float
    action: Action
    tripped: bool

    @property
    def reason(self) -> str:
        """One line for a log or a fault's reason."""
        if not self.tripped:
            return (
                f"detector {self.name!r} cleared: {self.signal} {self.value:.6g} {self.unit} back inside "
                f"{self.bound:.6g} {self.unit}"
            )
        side = "above" if self.value > self.bound else "below" if self.value < self.bound else "beyond"
        return (
            f"detector {self.name!r} ({self.action.name.lower()}): {self.signal} {self.value:.6g} {self.unit} "
            f"{side} {self.bound:.6g} {self.unit}"
        )


class _Detector:
    """One detector's configuration and state (slots: read on the walk of a busy cycle)."""

    __slots__ = (
        "action", "clear_hi", "clear_lo", "count", "hi", "index", "latched", "lo", "name", "persistence", "signal",
        "slot", "trip_bound", "trip_cycle", "trip_value", "tripped",
    )  # fmt: skip

    def __init__(self, index: int, d: DetectorConfig) -> None:
        self.index = index
        self.name = d.name
        self.signal = d.signal
        self.slot = SIGNALS.index(d.signal)
        self.lo = -_INF if d.lower is None else float(d.lower)
        self.hi = _INF if d.upper is None else float(d.upper)
        self.clear_lo = self.lo + d.hysteresis
        self.clear_hi = self.hi - d.hysteresis
        self.action = Action[d.action.upper()]
        self.latched = d.latched
        self.persistence = d.persistence
        self.count = 0
        self.tripped = False
        self.trip_cycle = -1  # the last trip: its cycle, value and bound (references only: nothing allocated)
        self.trip_value = math.nan
        self.trip_bound = math.nan


class DetectorBank:
    """The detectors of one run, built once; :meth:`check` once per cycle."""

    __slots__ = ("_band", "_dets", "_quiet", "_values", "dropped", "events", "worst")

    def __init__(self, detectors: Sequence[DetectorConfig] = ()) -> None:
        if any(d.signal not in SIGNALS for d in detectors):
            raise ValueError("a detector's signal has no channel (the config check refuses it)")
        self._dets = tuple(_Detector(i, d) for i, d in enumerate(detectors))
        band = [-_INF, _INF] * len(SIGNALS)  # per signal: the band inside every detector on it
        for d in self._dets:
            band[2 * d.slot] = max(band[2 * d.slot], d.lo)
            band[2 * d.slot + 1] = min(band[2 * d.slot + 1], d.hi)
        self._band = tuple(band)
        self._values = [0.0] * len(SIGNALS)
        self._quiet = True
        self.worst = -1  # index of the detector whose action check() returned; -1: none
        self.events: list[DetectorEvent] = []
        self.dropped = 0

    @classmethod
    def of(cls, detectors: Sequence[DetectorConfig]) -> DetectorBank:
        """The bank of a config's ``detectors`` (``DaemonConfig.detectors``)."""
        return cls(detectors)

    def __len__(self) -> int:
        return len(self._dets)

    def check(
        self,
        cycle: int,
        position: float,
        load_pressure: float,
        p1: float,
        p2: float,
        following_error: float,
        velocity: float,
        command: float,
    ) -> Action:
        """This cycle's values (m, Pa, Pa, Pa, m, m/s, V; following_error = reference - position): the most severe
        action of the tripped detectors (``NONE``: none), the first in config order of that action in
        :attr:`worst`."""
        if self._quiet:
            ylo, yhi, llo, lhi, alo, ahi, blo, bhi, elo, ehi, vlo, vhi, ulo, uhi = self._band
            if (
                ylo <= position <= yhi
                and llo <= load_pressure <= lhi
                and alo <= p1 <= ahi
                and blo <= p2 <= bhi
                and elo <= following_error <= ehi
                and vlo <= velocity <= vhi
                and ulo <= command <= uhi
            ):
                return _NONE
        values = self._values
        values[0] = position
        values[1] = load_pressure
        values[2] = p1
        values[3] = p2
        values[4] = following_error
        values[5] = velocity
        values[6] = command
        return self._walk(cycle, values)

    def _walk(self, cycle: int, values: list[float]) -> Action:
        """Every detector, on a cycle something is beyond a band or a detector is counting or tripped."""
        worst = _NONE
        self.worst = -1
        quiet = True
        for d in self._dets:
            x = values[d.slot]
            if d.tripped:
                if not d.latched and d.clear_lo <= x <= d.clear_hi:
                    d.tripped = False
                    d.count = 0
                    self._event(cycle, d, x, d.clear_lo if x - d.clear_lo < d.clear_hi - x else d.clear_hi, False)
                    continue
            elif d.lo <= x <= d.hi:
                d.count = 0
                continue
            else:
                d.count += 1
                if d.count < d.persistence:
                    quiet = False
                    continue
                d.tripped = True
                d.trip_cycle = cycle
                d.trip_value = x
                d.trip_bound = d.hi if x > d.hi else d.lo if x < d.lo else math.nan
                self._event(cycle, d, x, d.trip_bound, True)
            quiet = False
            if d.action > worst:
                worst = d.action
                self.worst = d.index
        self._quiet = quiet
        return worst

    def _event(self, cycle: int, d: _Detector, value: float, bound: float, tripped: bool) -> None:
        if len(self.events) >= MAX_PENDING:
            self.dropped += 1
            return
        self.events.append(
            DetectorEvent(cycle, d.index, d.name, d.signal, SIGNAL_UNITS[d.signal], value, bound, d.action, tripped)
        )

    def reset(self) -> bool:
        """Clear every detector, latched or not, and its count (an operator's reset); returns whether one was
        tripped. A value still beyond trips its detector again after its persistence."""
        was = any(d.tripped for d in self._dets)
        for d in self._dets:
            d.tripped = False
            d.count = 0
        self._quiet = True
        self.worst = -1
        return was

    def take_events(self) -> list[DetectorEvent]:
        ev = self.events
        self.events = []
        return ev

    def tripped(self) -> list[str]:
        """Names of the tripped detectors, in config order (status; not for the hot path)."""
        return [d.name for d in self._dets if d.tripped]

    def tripped_at_least(self, action: Action) -> list[tuple[str, str]]:
        """(name, action) of the tripped detectors of ``action`` or more severe, most severe first (then config
        order): what refuses a ``start`` or ``resume`` (rare path)."""
        found = sorted((d for d in self._dets if d.tripped and d.action >= action), key=lambda d: -d.action)
        return [(d.name, d.action.name.lower()) for d in found]

    def name(self, index: int) -> str:
        return self._dets[index].name

    def reason(self, index: int) -> str:
        """Why detector ``index`` (:attr:`worst`) tripped last, for a fault's reason or a log (rare path)::

            detector 'runaway' (interlock): velocity 0.25 m/s above 0.2 m/s for 3 cycles (cycle 1234)
        """
        d = self._dets[index]
        x, b = d.trip_value, d.trip_bound
        side = "above" if x > b else "below" if x < b else "beyond"
        shown = f"{b:.6g} {SIGNAL_UNITS[d.signal]}" if not math.isnan(b) else f"{d.lo:.6g}..{d.hi:.6g}"
        return (
            f"detector {d.name!r} ({d.action.name.lower()}): {d.signal} {x:.6g} {SIGNAL_UNITS[d.signal]} {side} "
            f"{shown} for {d.persistence} cycle{'s' if d.persistence > 1 else ''} (cycle {d.trip_cycle})"
        )
