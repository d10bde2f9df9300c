"""Running an emulator on a real clock: absolute deadlines, sleep until ~200 us before each, then spin.

Sleeping to the deadline alone wakes ~140 us late at the median on a stock kernel; spinning the whole period
burns a CPU (and is time-sliced or RT-throttled); sleeping to ``deadline - spin_margin`` then spinning on the
clock wakes within a microsecond at the median for a few per cent of CPU more. ``time.sleep(0)`` is never used
to yield (it costs ~100 us). A wake later than a whole period skips the missed deadlines (counted) instead of
running them back to back: :meth:`Emulator.step` integrates whatever time has passed anyway.

:class:`EmulatorThread` runs this in a thread of the caller's process (for the embedded simulation, where it
competes for the GIL with the control loop: prefer the lock-step use there, the loop calling
``emulator.step(now_ns)`` itself); ``hild-sim`` runs the same loop in the main thread of a process of its own.
"""

from __future__ import annotations

import ctypes
import logging
import threading
import time
from collections.abc import Callable

from sim_target.emulator import Emulator
from sim_target.errors import SimConfigError, SimOperationError

log = logging.getLogger(__name__)

Clock = Callable[[], int]
Sleep = Callable[[float], None]

PR_SET_TIMERSLACK = 29


def set_timer_slack(ns: int = 1) -> bool:
    """Set the calling thread's timer slack [ns] (Linux ``prctl``); False where that is not possible."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


class Pacer:
    """Absolute deadlines every ``period_ns`` on ``clock``: sleep, then spin the last ``spin_margin_ns``.

    Attributes
    ----------
    deadline : int
        The next deadline [ns on ``clock``].
    cycles, skipped : int
        Deadlines waited for, and deadlines skipped because a wake came more than a period late.
    late_max_ns : int
        Latest wake after its deadline.
    """

    __slots__ = ("_clock", "_margin", "_period", "_sleep", "cycles", "deadline", "late_max_ns", "skipped")

    def __init__(self, period_ns: int, clock: Clock, sleep: Sleep = time.sleep, spin_margin_ns: int = 200_000) -> None:
        if period_ns <= 0:
            raise SimConfigError(f"pacer period_ns = {period_ns!r}: expected a positive number of ns")
        if spin_margin_ns < 0:
            raise SimConfigError(f"pacer spin_margin_ns = {spin_margin_ns!r}: expected >= 0 ns")
        self._period = int(period_ns)
        self._clock = clock
        self._sleep = sleep
        self._margin = int(spin_margin_ns)
        self.deadline = 0
        self.cycles = self.skipped = self.late_max_ns = 0

    def start(self, first_deadline_ns: int) -> None:
        self.deadline = first_deadline_ns

    def wait(self) -> int:
        """Return at the next deadline (the clock's reading then, >= the deadline) and schedule the one after."""
        deadline = self.deadline
        clock = self._clock
        now = clock()
        remaining = deadline - now
        if remaining > self._margin:
            self._sleep((remaining - self._margin) * 1e-9)
        while now < deadline:
            now = clock()
        late = now - deadline
        if late > self.late_max_ns:
            self.late_max_ns = late
        period = self._period
        if late >= period:
            missed = late // period
            self.skipped += missed
            deadline += missed * period
        self.deadline = deadline + period
        self.cycles += 1
        return now


def run_paced(emulator: Emulator, pacer: Pacer, stop: Callable[[], bool], until_ns: int | None = None) -> None:
    """Step ``emulator`` at every deadline of ``pacer`` until ``stop()`` is true or the clock passes ``until_ns``."""
    step, wait = emulator.step, pacer.wait
    while not stop():
        now = wait()
        step(now)
        if until_ns is not None and now >= until_ns:
            return


class EmulatorThread:
    """An :class:`Emulator` stepped in a thread at ``rate`` (default its integration rate).

    Parameters
    ----------
    emulator : Emulator
    clock : callable
        Monotonic clock [ns]; the emulator's time.
    rate : float, optional
        Steps per second [Hz].
    spin_margin : float
        Spin before each deadline [s].
    sleep : callable
        ``time.sleep`` (injectable with the clock, for tests).

    Attributes
    ----------
    pacer : Pacer
        Its cycle counts.
    error : BaseException or None
        What ended the thread, if it was not :meth:`stop`.
    cpu_s : float
        CPU time of the thread [s], set when it ends.
    """

    def __init__(
        self,
        emulator: Emulator,
        clock: Clock = time.monotonic_ns,
        *,
        rate: float | None = None,
        spin_margin: float = 200e-6,
        sleep: Sleep = time.sleep,
        name: str = "hild-emulator",
    ) -> None:
        rate = emulator.spec.integration_rate if rate is None else rate
        if not (isinstance(rate, int | float) and 1.0 <= rate <= 100_000.0):
            raise SimConfigError(f"emulator thread rate = {rate!r}: expected a number in [1, 100000] Hz")
        self.emulator = emulator
        self.rate = float(rate)
        self._clock = clock
        self.pacer = Pacer(round(1e9 / rate), clock, sleep, round(spin_margin * 1e9))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = False
        self.error: BaseException | None = None
        self.cpu_s = 0.0

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def start(self) -> None:
        """Start stepping (once; a stopped thread cannot be restarted)."""
        if self._started:
            raise SimOperationError("the emulator thread was already started; make a new EmulatorThread")
        self._started = True
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop and join; safe to call again, and before :meth:`start`."""
        self._stop.set()
        if self._started and self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("the emulator thread did not stop within %.1f s", timeout)

    def __enter__(self) -> EmulatorThread:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        set_timer_slack(1)
        cpu0 = time.thread_time()
        try:
            self.pacer.start(self._clock())
            run_paced(self.emulator, self.pacer, self._stop.is_set)
        except Exception as err:  # the thread must not die silently: keep it for the owner, log it once
            self.error = err
            log.exception("the emulator thread stopped on an error")
        finally:
            self.cpu_s = time.thread_time() - cpu0
