"""The transducers' calibrations in a run: applied in the driver, checked for their due dates, zeroed.

Each ``[calibration.<channel>]`` of the config (:class:`~hild.daemon.config.CalibrationConfig`) is applied in the
driver (:meth:`~drivers.base.IODriver.calibrate`) to the decoded engineering value: ``scale * decoded + offset
+ zero``, one multiply-add per frame, nothing allocated. ``zero`` is the run's auto-zero of the load cell
(``hild ctl zero force``): it starts at 0 and lives in the run only, recorded in every run archive it applies
to; a restart comes back with the certificate's offset alone, and the operator zeros again with the specimen
unloaded (a zero is of one set-up: the grips, the specimen's weight, the bridge's temperature; one carried over
a restart would be applied silently to a set-up nobody checked).

The zero runs on the loop's rare path (the loop wakes it every cycle while :attr:`Transducers.zeroing`): it
averages the fresh valid readings of ``[calibration] zero_window``, refuses when the state changes, the cell
delivers too few samples, or the zero would exceed ``zero_limit`` of the full scale (a loaded specimen, a
damaged cell), and otherwise applies the new offset in one call between two reads: nothing is half-applied.

A start (``hild ctl start``, autostart) with a calibration past its due date is refused or warned
(``[calibration] past_due``); the date is read from ``today``, injected (tests do not depend on the day).
"""

from __future__ import annotations

import datetime
import logging
import math
from collections.abc import Callable
from typing import Any

from drivers.base import IODriver
from hild.daemon.commands import OpState
from hild.daemon.config import CALIBRATED, FULL_SCALE_MAX, CalibrationConfig

log = logging.getLogger(__name__)

#: Readings a zero needs, as a fraction of its window's cycles (the cell sends one per cycle).
ZERO_MIN_FILL = 0.8


class Transducers:
    """The calibrations of one run, applied to ``driver``; ``rate`` [Hz] sizes the zero's window, ``today`` is
    the calendar the due dates are read on (local date, as a certificate gives it)."""

    def __init__(
        self,
        cfg: CalibrationConfig,
        driver: IODriver,
        rate: float,
        today: Callable[[], datetime.date] = datetime.date.today,
    ) -> None:
        self.cfg = cfg
        self.driver = driver
        self.today = today
        self.channels = cfg.channels()
        self.zero = dict.fromkeys(self.channels, 0.0)
        self.zeroed_utc = dict.fromkeys(self.channels, "")
        for name in self.channels:
            self._apply(name)
        #: what every run archive records (replaced whole when a zero changes: readers keep their copy)
        self.record: tuple[dict[str, Any], ...] = self._record()
        #: a zero is averaging: the loop wakes the rare path every cycle until it ends
        self.zeroing = False
        self._window = max(1, round(cfg.zero_window * rate))
        self._channel = ""
        self._state: OpState | None = None
        self._cycles = self._n = 0
        self._sum = 0.0
        self._done: Callable[[bool, str], None] | None = None
        for line in self.past_due():
            log.warning("%s", line)

    def _apply(self, name: str) -> None:
        cal = self.channels[name]
        inp, field = CALIBRATED[name]
        self.driver.calibrate(inp, field, cal.scale, cal.offset + self.zero[name])

    def _record(self) -> tuple[dict[str, Any], ...]:
        return tuple(
            {
                "channel": name,
                "serial": cal.serial,
                "calibrated": cal.calibrated.isoformat(),
                "due": cal.due.isoformat(),
                "full_scale": cal.full_scale,
                "unit": FULL_SCALE_MAX[name][1],
                "scale": cal.scale,
                "offset": cal.offset,
                "zero": self.zero[name],
                "zeroed_utc": self.zeroed_utc[name],
            }
            for name, cal in self.channels.items()
        )

    # -- due dates -------------------------------------------------------------------------------------------
    def past_due(self) -> list[str]:
        """One line per calibration past its due date today."""
        today = self.today()
        return [
            f"calibration.{name}: serial {cal.serial!r} was due {cal.due.isoformat()} (calibrated "
            f"{cal.calibrated.isoformat()}; today is {today.isoformat()})"
            for name, cal in self.channels.items()
            if today > cal.due
        ]

    def start_refused(self) -> str | None:
        """Why a start is refused for a past-due calibration (``past_due = "refuse"``), else None; with
        ``"warn"`` each is logged as a WARNING and the start goes on (the caller tells the operator)."""
        lines = self.past_due()
        if not lines:
            return None
        if self.cfg.past_due == "refuse":
            return "; ".join(lines) + ": recalibrate before a test (calibration.past_due = 'refuse')"
        for line in lines:
            log.warning("start with a past-due calibration: %s", line)
        return None

    # -- the auto-zero (the loop's rare path) ----------------------------------------------------------------
    def begin_zero(self, channel: str, state: OpState, done: Callable[[bool, str], None]) -> str | None:
        """Start zeroing ``channel`` in operator state ``state``; ``done(accepted, reason)`` is called when it ends.
        None: begun; otherwise why not (nothing begun)."""
        if self.zeroing:
            return f"a zero of {self._channel} is under way"
        cal = self.channels.get(channel)
        if cal is None:
            return (
                f"{channel}: no [calibration.{channel}] table in the config: a zero belongs to a calibration "
                "(serial, dates, full scale); add one first"
            )
        inp, field = CALIBRATED[channel]
        sample = getattr(self.driver.measurement, inp)
        reading = getattr(sample, field)
        if not (sample.valid and math.isfinite(reading)):
            return f"{channel}: the transducer gives no valid reading (none on the bus, stale or faulted)"
        why = self._beyond(channel, reading)
        if why is not None:
            return why
        self.zeroing = True
        self._channel, self._state, self._done = channel, state, done
        self._cycles = self._n = 0
        self._sum = 0.0
        return None

    def _beyond(self, channel: str, mean: float) -> str | None:
        cal, u = self.channels[channel], FULL_SCALE_MAX[channel][1]
        new = self.zero[channel] - mean
        limit = self.cfg.zero_limit * cal.full_scale
        if abs(new) <= limit:
            return None
        return (
            f"{channel}: reads {mean:.6g} {u}, so its zero would be {new:.6g} {u}, beyond calibration.zero_limit = "
            f"{self.cfg.zero_limit:g} of full_scale {cal.full_scale:g} {u} (+-{limit:.6g} {u}): unload the specimen "
            "(or check the cell)"
        )

    def step(self, state: OpState) -> None:
        """One cycle of a zero under way (the rare path, after this cycle's read)."""
        channel = self._channel
        if state != self._state:
            self._end(False, f"zero of {channel} abandoned: the state changed to {state}; nothing applied")
            return
        inp, field = CALIBRATED[channel]
        sample = getattr(self.driver.measurement, inp)
        self._cycles += 1
        if sample.fresh and sample.valid:
            v = getattr(sample, field)
            if math.isfinite(v):
                self._sum += v
                self._n += 1
        if self._cycles < self._window:
            return
        need = math.ceil(ZERO_MIN_FILL * self._window)
        if self._n < need:
            self._end(
                False,
                f"zero of {channel}: {self._n} valid readings in {self._window} cycles, at least {need} needed; "
                "nothing applied",
            )
            return
        mean = self._sum / self._n
        why = self._beyond(channel, mean)
        if why is not None:
            self._end(False, why + "; nothing applied")
            return
        old = self.zero[channel]
        self.zero[channel] = old - mean
        self.zeroed_utc[channel] = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        self._apply(channel)
        self.record = self._record()
        u = FULL_SCALE_MAX[channel][1]
        self._end(
            True,
            f"{channel} zeroed: it read {mean:.6g} {u} (mean of {self._n}); zero {old:.6g} -> "
            f"{self.zero[channel]:.6g} {u} (serial {self.channels[channel].serial}, this run)",
        )

    def cancel(self, reason: str) -> None:
        """End a zero under way without applying it (the daemon stops)."""
        if self.zeroing:
            self._end(False, f"zero of {self._channel} abandoned: {reason}; nothing applied")

    def _end(self, accepted: bool, reason: str) -> None:
        done, self._done = self._done, None
        self.zeroing = False
        if done is not None:
            done(accepted, reason)
