"""Per-cycle timing statistics of the control loop, recorded without allocation.

:class:`CycleRecorder` holds preallocated ``array.array('q')`` rings (all integer nanoseconds) written by
index from the loop; nothing grows while the loop runs. The :class:`~hild.host.timing.Ticker` records
each cycle's lateness, measured period and compute time (wake-up to the next wait); the daemon adds the
cycle's work span (sensors read to command sent, the telemetry row's ``compute_us``) and its plant step. Percentiles
are computed afterwards (or from a status request, off the hot path) by :meth:`CycleRecorder.summary`.

Percentiles use the nearest-rank definition: the p-quantile of ``n`` sorted samples is the sample of rank
``ceil(p * n)``, an observed value (never an interpolation between two), as latency tools report them.

A summary sorts the window (a few ms for 65k cycles) and holds the GIL meanwhile, which delays the loop if it
runs in another thread: compute it after the run or rarely. For a live status the recorder keeps running
counters that cost one comparison per cycle: :attr:`CycleRecorder.late_count`, ``max_lateness_ns`` and
``max_compute_ns``.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

from hild.errors import ConfigError

T = TypeVar("T", int, float)

#: The quantiles every summary reports.
QUANTILES = (0.50, 0.90, 0.99, 0.999)


@dataclass(frozen=True)
class Percentiles:
    """Distribution of one per-cycle quantity [ns]; all zero when ``count == 0``."""

    count: int
    p50: int
    p90: int
    p99: int
    p999: int
    max: int
    mean: float

    def scaled(self, factor: float) -> dict[str, float]:
        """The fields as a dict, values multiplied by ``factor`` (e.g. ``1e-3`` for µs); count unscaled."""
        return {
            "count": self.count,
            "p50": self.p50 * factor,
            "p90": self.p90 * factor,
            "p99": self.p99 * factor,
            "p999": self.p999 * factor,
            "max": self.max * factor,
            "mean": self.mean * factor,
        }


def quantile(ordered: Sequence[T], q: float) -> T:
    """The nearest-rank ``q``-quantile (0 < q <= 1) of the non-empty, sorted ``ordered``: rank ``ceil(q * n)``."""
    return ordered[min(len(ordered), max(1, math.ceil(q * len(ordered)))) - 1]


def percentiles(values: Sequence[int]) -> Percentiles:
    """p50/p90/p99/p99.9/max/mean of ``values`` (nearest rank); allocates a sorted copy."""
    n = len(values)
    if n == 0:
        return Percentiles(0, 0, 0, 0, 0, 0, 0.0)
    ordered = sorted(values)
    p50, p90, p99, p999 = (quantile(ordered, q) for q in QUANTILES)
    return Percentiles(n, p50, p90, p99, p999, ordered[-1], math.fsum(ordered) / n)


def count_above(values: Sequence[int], threshold: int) -> int:
    """How many of ``values`` are strictly above ``threshold``."""
    return sum(1 for v in values if v > threshold)


@dataclass(frozen=True)
class LoopSummary:
    """What a run of the loop looked like, over the samples the recorder holds."""

    cycles: int  # cycles recorded in total (may exceed the window)
    window: int  # cycles the percentiles cover (the most recent ones)
    lateness: Percentiles
    period: Percentiles
    compute: Percentiles
    max_lateness_ns: int  # over every recorded cycle, not just the window
    max_compute_ns: int  # likewise
    late_threshold_ns: int
    late_per_10k: float  # cycles of the window later than late_threshold_ns, per 10000


class CycleRecorder:
    """Preallocated rings of the last ``capacity`` cycles' lateness, period and compute time [ns].

    Parameters
    ----------
    capacity : int
        Cycles kept; older ones are overwritten. 65536 cycles (65 s at 1 kHz) take 1.5 MiB.
    late_threshold_ns : int
        Cycles woken later than this are counted in :attr:`late_count` (over the whole run) [ns].
    """

    def __init__(self, capacity: int = 65536, late_threshold_ns: int = 100_000) -> None:
        if not isinstance(capacity, int) or capacity <= 0:
            raise ConfigError(f"recorder capacity must be a positive integer of cycles, got {capacity!r}")
        if not isinstance(late_threshold_ns, int) or late_threshold_ns < 0:
            raise ConfigError(f"recorder late_threshold_ns must be an integer >= 0, got {late_threshold_ns!r}")
        self.capacity = capacity
        self.late_threshold_ns = late_threshold_ns
        zeros = bytes(8 * capacity)
        self._lateness = array("q", zeros)
        self._period = array("q", zeros)
        self._compute = array("q", zeros)
        self._work = array("q", zeros)
        self._plant = array("q", zeros)
        self.count = 0  # cycles recorded
        self.work_count = 0  # work spans recorded (the daemon's cycles that got as far)
        self.compute_count = 0  # compute times recorded (one behind while a cycle runs)
        self.max_lateness_ns = 0
        self.max_compute_ns = 0
        self.late_count = 0  # cycles later than late_threshold_ns, whole run

    def record(self, lateness_ns: int, period_ns: int, previous_compute_ns: int) -> None:
        """Record a cycle's wake-up and the compute time of the cycle before it (ignored for the first)."""
        n = self.count
        cap = self.capacity
        i = n % cap
        self._lateness[i] = lateness_ns
        self._period[i] = period_ns
        if n:
            self._compute[(n - 1) % cap] = previous_compute_ns
            self.compute_count = n
            if previous_compute_ns > self.max_compute_ns:
                self.max_compute_ns = previous_compute_ns
        if lateness_ns > self.max_lateness_ns:
            self.max_lateness_ns = lateness_ns
        if lateness_ns > self.late_threshold_ns:
            self.late_count += 1
        self.count = n + 1

    def record_last_compute(self, compute_ns: int) -> None:
        """Record the compute time of the last cycle, once the loop has stopped."""
        if self.count:
            self._compute[(self.count - 1) % self.capacity] = compute_ns
            self.compute_count = self.count
            self.max_compute_ns = max(self.max_compute_ns, compute_ns)

    def record_work(self, work_ns: int, plant_ns: int) -> None:
        """Record the current cycle's work span (sensors read to command sent) and plant step [ns].

        Call after the cycle's :meth:`record` (the ticker's wait), at most once per cycle.
        """
        n = self.count
        if n:
            i = (n - 1) % self.capacity
            self._work[i] = work_ns
            self._plant[i] = plant_ns
            self.work_count = n

    def reset(self) -> None:
        """Forget every sample (the arrays are kept)."""
        self.count = self.compute_count = self.max_lateness_ns = self.max_compute_ns = self.late_count = 0
        self.work_count = 0

    def _window(self, data: array, n: int) -> list[int]:
        """The last ``min(n, capacity)`` samples of ``data`` in chronological order."""
        cap = self.capacity
        if n <= cap:
            return data[:n].tolist()
        start = n % cap
        return data[start:].tolist() + data[:start].tolist()

    def lateness(self) -> list[int]:
        """Lateness of the cycles in the window, oldest first [ns]."""
        return self._window(self._lateness, self.count)

    def periods(self) -> list[int]:
        """Measured periods of the cycles in the window, oldest first [ns]."""
        return self._window(self._period, self.count)

    def compute(self) -> list[int]:
        """Compute times of the cycles in the window whose cycle has ended, oldest first [ns]."""
        return self._window(self._compute, self.compute_count)

    def work(self) -> list[int]:
        """Work spans (sensors read to command sent) of the cycles in the window, oldest first [ns]."""
        return self._window(self._work, self.work_count)

    def plant(self) -> list[int]:
        """Plant step times of the cycles in the window, oldest first [ns] (0 when no plant runs)."""
        return self._window(self._plant, self.work_count)

    def summary(self, late_threshold_ns: int | None = None) -> LoopSummary:
        """Percentiles of the window and the rate of cycles later than ``late_threshold_ns`` per 10k.

        The threshold defaults to the recorder's own. Allocates and sorts: not for the hot path.
        """
        if late_threshold_ns is None:
            late_threshold_ns = self.late_threshold_ns
        late = self.lateness()
        window = len(late)
        over = count_above(late, late_threshold_ns)
        return LoopSummary(
            cycles=self.count,
            window=window,
            lateness=percentiles(late),
            period=percentiles(self.periods()),
            compute=percentiles(self.compute()),
            max_lateness_ns=self.max_lateness_ns,
            max_compute_ns=self.max_compute_ns,
            late_threshold_ns=late_threshold_ns,
            late_per_10k=(1e4 * over / window) if window else 0.0,
        )
