"""Paced loops for the synthetic producer, the tests and the benchmarks: the daemon's timing strategy.

Absolute deadlines; sleep until ``deadline - margin``, then spin on ``perf_counter_ns``; a cycle that ends
past the next deadline skips the missed ones (never catches up in a burst). Clock and sleep are injectable.
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class LoopStats:
    """Timing of a paced run: lateness of each executed cycle (us) and deadlines skipped."""

    cycles: int
    overruns: int
    lateness_us: array
    compute_us: array
    cpu_s: float
    wall_s: float


def spin_work(n: int) -> float:
    """About ``n`` iterations of scalar float work (stands in for the control law)."""
    x = 0.1
    for _ in range(n):
        x = math.sin(x * 1.0001 + 0.3) * 0.9 + 0.05
    return x


def calibrate_work(target_us: float) -> int:
    """Iterations of :func:`spin_work` that take about ``target_us`` back to back on this machine."""
    n = 1000
    t0 = time.perf_counter_ns()
    spin_work(n)
    per = (time.perf_counter_ns() - t0) / n / 1e3
    return max(1, round(target_us / per))


def set_timer_slack_ns(ns: int = 1) -> bool:
    """Set this thread's timer slack (Linux prctl PR_SET_TIMERSLACK); return whether it worked."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(29, ns, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def paced_loop(
    duration_s: float,
    body: Callable[[int, float, float], None],
    period_ns: int = 1_000_000,
    margin_ns: int = 200_000,
    clock: Callable[[], int] = time.perf_counter_ns,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopStats:
    """Run ``body(cycle, t_s, lateness_us)`` at absolute deadlines for ``duration_s``.

    ``t_s`` is the cycle's scheduled time since start. A cycle that ends past the next deadline skips the
    missed deadlines (counted in ``overruns``); cycle indices skip with them.
    """
    n_max = int(duration_s * 1e9 / period_ns)
    lateness = array("d", bytes(8 * n_max))
    compute = array("d", bytes(8 * n_max))
    start = clock()
    cpu0 = time.process_time()
    due = start + period_ns
    cycle = 1
    done = overruns = 0
    while cycle <= n_max:
        rem = due - margin_ns - clock()
        if rem > 0:
            sleep(rem * 1e-9)
        now = clock()
        while now < due:
            now = clock()
        late_us = (now - due) * 1e-3
        body(cycle, (due - start) * 1e-9, late_us)
        end = clock()
        lateness[done] = late_us
        compute[done] = (end - now) * 1e-3
        done += 1
        due += period_ns
        cycle += 1
        if end >= due:
            k = (end - due) // period_ns + 1
            overruns += k
            due += k * period_ns
            cycle += k
    return LoopStats(
        done, overruns, lateness[:done], compute[:done], time.process_time() - cpu0, (clock() - start) * 1e-9
    )


def quantiles_us(values: array, qs: tuple[float, ...] = (0.5, 0.9, 0.99, 0.999)) -> dict[str, float]:
    """Nearest-rank quantiles of ``values``, keyed ``p50``, ``p90``, ``p99``, ``p99.9``."""
    s = sorted(values)
    if not s:
        return {f"p{q * 100:g}": math.nan for q in qs}
    return {f"p{q * 100:g}": s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))] for q in qs}
