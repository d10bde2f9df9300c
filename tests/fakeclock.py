"""A fake monotonic clock and sleep for loop tests: time moves only when the test or the code says so."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import can
import pytest


class FakeClock:
    """Integer-nanosecond clock; :meth:`sleep` advances it, every read costs ``read_cost_ns``.

    Parameters
    ----------
    start_ns : int
        Initial clock value [ns].
    read_cost_ns : int
        How far each read advances the clock [ns] (> 0 so that spin loops end).
    oversleep_ns : int
        How much later than asked every sleep ends [ns]; negative to end early.
    keep_sleeps : bool
        Keep every sleep duration in :attr:`sleeps` (off for allocation tests).
    """

    def __init__(
        self, start_ns: int = 10**12, read_cost_ns: int = 0, oversleep_ns: int = 0, keep_sleeps: bool = True
    ) -> None:
        self.now = start_ns
        self.read_cost_ns = read_cost_ns
        self.oversleep_ns = oversleep_ns
        self.keep_sleeps = keep_sleeps
        self.sleeps: list[float] = []
        self.sleep_calls = 0
        self.reads = 0

    def __call__(self) -> int:
        self.reads += 1
        self.now += self.read_cost_ns
        return self.now

    def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            raise AssertionError(f"sleep called with {seconds!r} s: never sleep(0) or negative")
        self.sleep_calls += 1
        if self.keep_sleeps:
            self.sleeps.append(seconds)
        self.now += round(seconds * 1e9) + self.oversleep_ns

    def advance(self, ns: int) -> None:
        """The loop's work: time passes without a read."""
        self.now += ns


def stamped_bus(now_ns: Callable[[], int], **kwargs: Any) -> can.BusABC:
    """A ``virtual`` bus (``kwargs`` as for ``can.Bus``) whose sends carry ``now_ns()`` [ns] as their receive
    timestamp [s], as a kernel stamps frames on arrival: a receiver that reads the same clock (``CanDriver``'s
    ``rx_clock``) measures queue lags on it, not on the wall clock of the host running the test."""
    bus = can.Bus(interface="virtual", ignore_config=True, preserve_timestamps=True, **kwargs)
    send = bus.send

    def stamped(msg: can.Message, timeout: float | None = None) -> None:
        msg.timestamp = now_ns() * 1e-9
        send(msg, timeout)

    bus.send = stamped  # type: ignore[method-assign]
    return bus


@contextmanager
def hild_sim_on(clock: FakeClock) -> Iterator[None]:
    """``hild sim`` (its CLI, called in this process) with the loop on ``clock``: the run is the same on a busy
    host as on a quiet one, and takes as long as it computes."""
    import hild.cli.sim as sim_cli

    on_clock = functools.partial(sim_cli.simulate_in_loop, clock=clock, sleep=clock.sleep)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sim_cli, "simulate_in_loop", on_clock)
        yield
