"""Signal handling for the daemon: handlers only set flags, except where waiting would be unsafe.

* SIGTERM, SIGINT, SIGHUP: stop at the end of the current cycle (the loop commands the valve to null, enable off,
  and exits). A second one while stopping raises :class:`StopNow` at once.
* SIGUSR1: reset a latched fault (the daemon goes back through INIT and READY; nothing else changes).
* SIGABRT (systemd's watchdog), SIGQUIT: raise :class:`FatalSignal` in the loop's thread at once, so the
  ``finally`` of the loop sends the null command before the process ends; the command line exits 128+N.
* Once the safe stop has begun (:meth:`SignalFlags.hold`), a fatal or second stop signal is only recorded in
  :attr:`SignalFlags.pending`: raising then would cut the null command short.

Around a daemon run, the command line installs a :class:`CommandGuard`: before the daemon's handlers take over,
a stop or fatal signal raises :class:`FatalSignal` (start-up unwinds, the driver's close sends the null command);
once a daemon has begun its safe stop, one is only recorded, so the run's outputs are still written and the
command exits 128+N.

Before any of that, at the very top of the command line (before its heavy imports), :func:`install_early`
makes a SIGUSR1 harmless: without a handler its default action ends the process, and a reset sent while the
daemon starts (``systemctl kill -s USR1`` a moment too early) must not kill a daemon. Such a SIGUSR1 is ignored
(counted, and said in the log when the daemon's handlers take over), not remembered: nothing is latched in
memory before the daemon has read its latch, and a reset only ever clears a fault that is latched when it comes.

Handlers run in the main thread between bytecodes; the loop runs there too.
"""

from __future__ import annotations

import logging
import signal
import threading
from types import FrameType
from typing import Any


class FatalSignal(BaseException):
    """Raised from a signal handler: the process must end now (the valve is made safe on the way out)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signal.Signals(signum).name}")
        self.signum = signum


class StopNow(FatalSignal):
    """A second stop request while the daemon is already stopping."""


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
FATAL_SIGNALS = (signal.SIGABRT, signal.SIGQUIT)

log = logging.getLogger(__name__)

#: SIGUSR1s that came while no daemon handled them (before its handlers took over, or after it let go)
early_resets = [0]


def _on_early_reset(signum: int, frame: FrameType | None) -> None:
    early_resets[0] += 1


def install_early() -> None:
    """A SIGUSR1 before a daemon's handlers are in (or after they are restored) is counted and ignored, never
    fatal. Cheap (no import beyond the standard library's ``signal``): the first thing the command line does."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGUSR1, _on_early_reset)


#: Whether a daemon of this process has begun its safe stop since the last :meth:`CommandGuard.install`.
_safe_stop_begun = [False]


class SignalFlags:
    """Installs the handlers on :meth:`install`, restores the previous ones on :meth:`restore`."""

    def __init__(self) -> None:
        self.stop = False
        self.stop_signal = 0
        self.reset = False
        self.holding = False
        self.pending = 0
        self._previous: dict[int, Any] = {}

    def hold(self) -> None:
        """From now on (the safe stop), fatal and second stop signals are recorded in ``pending``, not raised."""
        self.holding = True
        _safe_stop_begun[0] = True

    def _on_stop(self, signum: int, frame: FrameType | None) -> None:
        if self.stop:
            if self.holding:
                self.pending = self.pending or signum
                return
            raise StopNow(signum)
        self.stop = True
        self.stop_signal = signum

    def _on_reset(self, signum: int, frame: FrameType | None) -> None:
        self.reset = True

    def _on_fatal(self, signum: int, frame: FrameType | None) -> None:
        if self.holding:
            self.pending = self.pending or signum
            return
        raise FatalSignal(signum)

    def install(self) -> SignalFlags:
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._on_stop)
        self._previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, self._on_reset)
        for sig in FATAL_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._on_fatal)
        if early_resets[0]:
            log.warning(
                "%d SIGUSR1 (fault reset) before the control loop started: ignored (a reset clears only a fault "
                "latched when it comes; send it again once the daemon runs)",
                early_resets[0],
            )
            early_resets[0] = 0
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def take_reset(self) -> bool:
        if self.reset:
            self.reset = False
            return True
        return False


class CommandGuard:
    """The command line's handlers for the stop and fatal signals, outside a daemon's own (see the module)."""

    def __init__(self) -> None:
        self.pending = 0
        self._previous: dict[int, Any] = {}

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if _safe_stop_begun[0]:
            self.pending = self.pending or signum
            return
        raise FatalSignal(signum)

    def install(self) -> CommandGuard:
        if threading.current_thread() is threading.main_thread():
            _safe_stop_begun[0] = False
            for sig in (*STOP_SIGNALS, *FATAL_SIGNALS):
                self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
