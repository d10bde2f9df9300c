"""The control loop's clock: absolute deadlines, the wait strategy and the overrun policy.

Deadlines are integer nanoseconds on ``time.perf_counter_ns()`` (CLOCK_MONOTONIC on Linux) and advance by
exactly one period, ``due += period``, so no error accumulates. Cycle ``k`` is scheduled at
``origin + k * period``; the cycle index therefore always gives the scheduled time, skipped cycles included.

Wait strategies (:class:`WaitStrategy`):

``sleep``
    ``time.sleep`` until the deadline. Cheapest in CPU; wakes late by the kernel's timer latency
    (measured on a non-real-time VM under SCHED_FIFO with 1 ns timer slack: p50 45 µs, p99 190 µs).
``sleep+spin``
    ``time.sleep`` until ``deadline - margin``, then read the clock until the deadline. The margin absorbs the
    timer latency; the spin costs about ``margin / period`` of a CPU. It pays under SCHED_FIFO; under the
    normal policy on a loaded host the spin spends the thread's fair share and the loop is preempted more
    often than with ``sleep`` (``benchmarks/bench_wakeup.py`` has the figures and the margin's choice).
``spin``
    Read the clock until the deadline. A CPU is burnt; under SCHED_FIFO the kernel's RT throttling
    (``sched_rt_runtime_us``) takes the CPU away from a thread that never sleeps. For comparison only.

``time.sleep(0)`` is never called: it costs ~100 µs (a full trip through the scheduler).

Overrun policy (skip, never catch up in a burst): when :meth:`Ticker.wait` is entered after the deadline of
the next cycle, that cycle overran. Every deadline that has passed is skipped, ``due`` advances by whole
periods to the first deadline at or after now, and the loop runs the next cycle there. The overrun, the
number of skipped cycles and the current streak of consecutive overruns are counted; a supervisor trips on the
streak.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from enum import StrEnum

from hild.errors import ConfigError
from hild.host.loopstats import CycleRecorder

#: Default sleep-then-spin margin [ns]; chosen with ``benchmarks/bench_wakeup.py`` (see its docstring).
DEFAULT_MARGIN_NS = 200_000

Clock = Callable[[], int]
Sleep = Callable[[float], None]


class WaitStrategy(StrEnum):
    """How :class:`Ticker` waits for a deadline."""

    SLEEP = "sleep"
    SLEEP_SPIN = "sleep+spin"
    SPIN = "spin"

    @classmethod
    def parse(cls, value: str | WaitStrategy) -> WaitStrategy:
        """The strategy named ``value``; :class:`~hild.errors.ConfigError` naming the valid ones otherwise."""
        try:
            return cls(value)
        except ValueError as err:
            valid = ", ".join(repr(s.value) for s in cls)
            raise ConfigError(f"wait strategy {value!r} is unknown: valid ones are {valid}") from err


class Tick:
    """What :meth:`Ticker.wait` reports about the cycle that starts now.

    The :class:`Ticker` owns one instance and updates it in place on every cycle (no allocation in the loop):
    read it before the next :meth:`Ticker.wait`, copy what must outlive the cycle.

    Attributes
    ----------
    index : int
        Cycle index; the cycle is scheduled at ``origin + index * period``. Skipped cycles advance it too.
    scheduled_ns : int
        The deadline of this cycle [ns, clock time].
    woke_ns : int
        Clock time at which the wait returned [ns].
    lateness_ns : int
        ``woke_ns - scheduled_ns`` [ns], >= 0.
    period_ns : int
        Measured period: ``woke_ns`` minus the previous cycle's ``woke_ns`` [ns] (from :meth:`Ticker.start`
        for the first cycle).
    compute_ns : int
        Time the previous cycle ran: from its wake-up to the entry into this wait [ns]; 0 for the first cycle.
    skipped : int
        Deadlines skipped just before this cycle because the previous one overran (0 normally).
    """

    __slots__ = ("compute_ns", "index", "lateness_ns", "period_ns", "scheduled_ns", "skipped", "woke_ns")

    def __init__(self) -> None:
        self.index = -1
        self.scheduled_ns = 0
        self.woke_ns = 0
        self.lateness_ns = 0
        self.period_ns = 0
        self.compute_ns = 0
        self.skipped = 0

    def __repr__(self) -> str:
        return (
            f"Tick(index={self.index}, scheduled_ns={self.scheduled_ns}, lateness_ns={self.lateness_ns}, "
            f"period_ns={self.period_ns}, compute_ns={self.compute_ns}, skipped={self.skipped})"
        )


class Ticker:
    """Owns the loop's absolute deadlines and waits for them.

    Parameters
    ----------
    period_ns : int
        Loop period [ns], e.g. ``1_000_000`` for 1 kHz.
    strategy : WaitStrategy or str
        ``"sleep"``, ``"sleep+spin"`` (default) or ``"spin"``.
    margin_ns : int
        For ``sleep+spin``: how long before the deadline the sleep ends and the spin begins [ns];
        ``0 <= margin_ns < period_ns``. Ignored by the other strategies.
    clock : callable
        Monotonic clock returning integer nanoseconds; ``time.perf_counter_ns`` by default.
    sleep : callable
        Sleep for a number of seconds; ``time.sleep`` by default. Called only with a positive argument.
    recorder : CycleRecorder, optional
        Receives every cycle's lateness, measured period and compute time (preallocated, no allocation).
    """

    def __init__(
        self,
        period_ns: int,
        *,
        strategy: WaitStrategy | str = WaitStrategy.SLEEP_SPIN,
        margin_ns: int = DEFAULT_MARGIN_NS,
        clock: Clock = time.perf_counter_ns,
        sleep: Sleep = time.sleep,
        recorder: CycleRecorder | None = None,
    ) -> None:
        if not isinstance(period_ns, int) or period_ns <= 0:
            raise ConfigError(f"loop period_ns must be a positive integer of nanoseconds, got {period_ns!r}")
        self.strategy = WaitStrategy.parse(strategy)
        if not isinstance(margin_ns, int) or not 0 <= margin_ns < period_ns:
            raise ConfigError(
                f"sleep+spin margin_ns must be an integer in [0, period_ns={period_ns}), got {margin_ns!r}"
            )
        self.period_ns = period_ns
        self.margin_ns = margin_ns
        self.recorder = recorder
        self._clock = clock
        self._sleep = sleep
        self.tick = Tick()
        self.origin_ns = 0
        self._due = 0
        self._started = False
        #: Cycles run (waits returned), skipped ones not included.
        self.cycles = 0
        #: Cycles that ended after the next deadline.
        self.overruns = 0
        #: Deadlines skipped because of overruns.
        self.skipped = 0
        #: Consecutive overruns up to the last cycle (0 after a cycle that ended in time).
        self.overrun_streak = 0
        #: Longest streak seen since :meth:`start`.
        self.max_overrun_streak = 0

    @classmethod
    def from_rate(cls, rate_hz: float, **kwargs: object) -> Ticker:
        """A ticker at ``rate_hz`` [Hz]; the period is rounded to whole nanoseconds."""
        if not rate_hz > 0:
            raise ConfigError(f"loop rate_hz must be > 0, got {rate_hz!r}")
        return cls(round(1e9 / rate_hz), **kwargs)  # type: ignore[arg-type]

    def start(self, first_deadline_ns: int | None = None) -> None:
        """Reset the counters and set the first deadline (default: one period from now)."""
        now = self._clock()
        due = now + self.period_ns if first_deadline_ns is None else first_deadline_ns
        self.origin_ns = due
        self._due = due
        tick = self.tick
        tick.index = -1
        tick.scheduled_ns = due - self.period_ns
        tick.woke_ns = now
        tick.lateness_ns = tick.period_ns = tick.compute_ns = tick.skipped = 0
        self.cycles = self.overruns = self.skipped = 0
        self.overrun_streak = self.max_overrun_streak = 0
        self._started = True

    @property
    def next_deadline_ns(self) -> int:
        """The deadline the next :meth:`wait` aims at, before any overrun is applied [ns]."""
        return self._due

    def wait(self) -> Tick:
        """End the current cycle, apply the overrun policy, wait for the next deadline and report it.

        Returns the ticker's :class:`Tick`, updated in place.
        """
        if not self._started:
            self.start()
        clock = self._clock
        period = self.period_ns
        tick = self.tick
        end = clock()
        due = self._due
        index = tick.index + 1
        compute = end - tick.woke_ns if index > 0 else 0
        if end > due:
            missed = (end - due + period - 1) // period
            due += missed * period
            index += missed
            self.skipped += missed
            self.overruns += 1
            streak = self.overrun_streak + 1
            self.overrun_streak = streak
            if streak > self.max_overrun_streak:
                self.max_overrun_streak = streak
        else:
            missed = 0
            self.overrun_streak = 0
        woke = self._wait_until(due, end)
        tick.period_ns = woke - tick.woke_ns
        tick.index = index
        tick.scheduled_ns = due
        tick.woke_ns = woke
        tick.lateness_ns = woke - due
        tick.compute_ns = compute
        tick.skipped = missed
        self._due = due + period
        self.cycles += 1
        recorder = self.recorder
        if recorder is not None:
            recorder.record(tick.lateness_ns, tick.period_ns, compute)
        return tick

    def stop(self) -> None:
        """End the loop: record the last cycle's compute time. :meth:`start` or :meth:`wait` begins anew."""
        if self._started and self.recorder is not None and self.cycles:
            self.recorder.record_last_compute(self._clock() - self.tick.woke_ns)
        self._started = False

    def ticks(self, count: int | None = None) -> Iterator[Tick]:
        """Yield the (shared, in-place updated) :class:`Tick` of ``count`` cycles, or forever if ``None``."""
        n = 0
        while count is None or n < count:
            yield self.wait()
            n += 1

    def _wait_until(self, deadline: int, now: int) -> int:
        """Wait with the configured strategy until ``deadline``; return the clock time at wake-up."""
        clock = self._clock
        strategy = self.strategy
        if strategy is WaitStrategy.SLEEP_SPIN:
            remaining = deadline - self.margin_ns - now
            if remaining > 0:
                self._sleep(remaining * 1e-9)
            now = clock()
            while now < deadline:
                now = clock()
            return now
        if strategy is WaitStrategy.SLEEP:
            sleep = self._sleep
            while now < deadline:  # loops only if a sleep returned early
                sleep((deadline - now) * 1e-9)
                now = clock()
            return now
        while now < deadline:
            now = clock()
        return now
