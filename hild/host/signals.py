"""Signal handling for the daemon: handlers only set flags, except where waiting would be unsafe.

* SIGTERM, SIGINT, SIGHUP: stop at the end of the current cycle (the loop commands the valve to null, enable off,
  and exits). A second one while stopping raises :class:`StopNow` at once.
* SIGUSR1: reset a latched fault (the daemon goes back through INIT and READY; nothing else changes).
* SIGABRT (systemd's watchdog), SIGQUIT: raise :class:`FatalSignal` in the loop's thread at once, so the
  ``finally`` of the loop sends the null command before the process ends.

Handlers run in the main thread between bytecodes; the loop runs there too.
"""

from __future__ import annotations

import signal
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


class SignalFlags:
    """Installs the handlers on :meth:`install`, restores the previous ones on :meth:`restore`."""

    def __init__(self) -> None:
        self.stop = False
        self.stop_signal = 0
        self.reset = False
        self._previous: dict[int, Any] = {}

    def _on_stop(self, signum: int, frame: FrameType | None) -> None:
        if self.stop:
            raise StopNow(signum)
        self.stop = True
        self.stop_signal = signum

    def _on_reset(self, signum: int, frame: FrameType | None) -> None:
        self.reset = True

    def _on_fatal(self, signum: int, frame: FrameType | None) -> None:
        raise FatalSignal(signum)

    def install(self) -> SignalFlags:
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._on_stop)
        self._previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, self._on_reset)
        for sig in FATAL_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._on_fatal)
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
