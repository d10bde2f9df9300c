"""Running an emulator on a real clock: the loop's :class:`hild.host.timing.Ticker` (absolute deadlines, sleep until
~200 us before each, then spin; missed deadlines skipped, never caught up in a burst; no ``time.sleep(0)``),
calling :meth:`Emulator.step` with each cycle's deadline (its scheduled time, not the wake time: with wake
times, the message instants, which start at the first one, would fall just after a later wake that came closer
to its deadline, and go out one step late). After a late wake ``step`` integrates whatever time has passed, so
the plant loses nothing; frames due meanwhile go out late, together.

:class:`EmulatorThread` runs this in a thread of the caller's process (the embedded simulation: it competes for
the GIL with the control loop, whose wake-ups it delays; the lock-step use, the loop calling
``emulator.step(now_ns)`` itself, avoids that); ``hild-sim`` runs the same loop in the main thread of a process
of its own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from hild.errors import ConfigError
from hild.host import rt
from hild.host.loopstats import CycleRecorder
from hild.host.timing import Clock, Sleep, Ticker
from sim_target.emulator import Emulator
from sim_target.errors import SimConfigError, SimOperationError

log = logging.getLogger(__name__)

#: Wait strategies a runner accepts (those of :class:`hild.host.timing.WaitStrategy` that sleep).
WAITS = ("sleep+spin", "sleep")


def set_timer_slack(ns: int = 1) -> bool:
    """Set the calling thread's timer slack [ns] with :func:`hild.host.rt.set_timer_slack`; False if refused."""
    return rt.set_timer_slack(ns, rt.default_syscalls()).applied


def make_ticker(
    rate: float,
    clock: Clock,
    sleep: Sleep = time.sleep,
    wait: str = "sleep+spin",
    spin_margin: float = 200e-6,
    recorder: CycleRecorder | None = None,
) -> Ticker:
    """A :class:`Ticker` stepping at ``rate`` [Hz]; :class:`SimConfigError` naming the bad argument."""
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 1.0 <= rate <= 100_000.0:
        raise SimConfigError(f"emulator runner rate = {rate!r}: expected a number in [1, 100000] Hz")
    if wait not in WAITS:
        raise SimConfigError(f"emulator runner wait = {wait!r}: expected one of {', '.join(WAITS)}")
    period = round(1e9 / rate)
    margin = round(spin_margin * 1e9) if wait == "sleep+spin" else 0
    try:
        return Ticker(period, strategy=wait, margin_ns=margin, clock=clock, sleep=sleep, recorder=recorder)
    except ConfigError as err:
        raise SimConfigError(
            f"emulator runner spin_margin = {spin_margin!r} s: expected >= 0 and below the period {period} ns"
        ) from err


def run_paced(emulator: Emulator, ticker: Ticker, stop: Callable[[], bool], until_ns: int | None = None) -> None:
    """Step ``emulator`` at every deadline of ``ticker`` until ``stop()`` is true or the clock passes
    ``until_ns``; the ticker must have been started."""
    step, wait = emulator.step, ticker.wait
    try:
        while not stop():
            now = wait().scheduled_ns  # the deadline, not the wake time: the emulator's time stays on its grid
            step(now)
            if until_ns is not None and now >= until_ns:
                return
    finally:
        ticker.stop()


class EmulatorThread:
    """An :class:`Emulator` stepped in a thread.

    Parameters
    ----------
    emulator : Emulator
    clock : callable
        Monotonic clock [ns]; the emulator's time.
    rate : float, optional
        Steps per second [Hz]; default the emulator's integration rate.
    wait : str
        ``"sleep+spin"`` (default) or ``"sleep"``.
    spin_margin : float
        Spin before each deadline [s] (``sleep+spin``).
    sleep : callable
        ``time.sleep`` (injectable with the clock, for tests).
    recorder : CycleRecorder, optional
        Receives every step's lateness, period and compute time.

    Attributes
    ----------
    ticker : Ticker
        Its deadlines and counts (cycles, overruns, skipped).
    error : Exception or None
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
        wait: str = "sleep+spin",
        spin_margin: float = 200e-6,
        sleep: Sleep = time.sleep,
        recorder: CycleRecorder | None = None,
        name: str = "hild-emulator",
    ) -> None:
        self.emulator = emulator
        self.rate = float(emulator.spec.integration_rate if rate is None else rate)
        self.ticker = make_ticker(emulator.spec.integration_rate if rate is None else rate, clock, sleep, wait,
                                  spin_margin, recorder)  # fmt: skip
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = False
        self.error: Exception | None = None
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

    def join(self, timeout: float | None = None) -> None:
        """Wait for the thread to end (after :meth:`stop`, or an error)."""
        if self._started:
            self._thread.join(timeout)

    def __enter__(self) -> EmulatorThread:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        set_timer_slack(1)
        cpu0 = time.thread_time()
        try:
            self.ticker.start()
            run_paced(self.emulator, self.ticker, self._stop.is_set)
        except Exception as err:  # the thread must not die silently: keep it for the owner, log it once
            self.error = err
            log.exception("the emulator thread stopped on an error")
        finally:
            self.cpu_s = time.thread_time() - cpu0
