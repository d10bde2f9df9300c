"""Synthetic telemetry rows and stand-in work, for the demo producer, tests and benchmarks.

:func:`synthetic_row` is a plausible row computed from the time alone (a loop closed on the plant model is the
demo producer's, :class:`hild.app.synthetic.PlantRig`); :func:`spin_work` stands in for a control law's CPU time.
The paced producer that publishes them (on the daemon's :class:`~hild.host.timing.Ticker`) is :mod:`hild.app.synthetic`.
"""

from __future__ import annotations

import math
import time

from hild.telemetry.schema import LoopState

NAN = math.nan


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


def synthetic_row(cycle: int, t: float, lateness_us: float = 0.0, compute_us: float = 0.0) -> tuple[float, ...]:
    """One plausible row: a 0.5 Hz sine reference tracked with a small lag, pressures, a sliding-mode law."""
    w = 2.0 * math.pi * 0.5
    yd = 0.05 * math.sin(w * t)
    yd1 = 0.05 * w * math.cos(w * t)
    truth = 0.05 * math.sin(w * (t - 0.004))
    y = truth + 2e-6 * math.sin(977.0 * t)
    e = yd - y
    p1 = 5e6 + 2e6 * math.sin(w * t + 0.3)
    p2 = 5e6 - 2e6 * math.sin(w * t + 0.3)
    u = max(-10.0, min(10.0, 400.0 * e + 2.0 * yd1))
    state = LoopState.ACTIVE if t >= 0.2 else LoopState.READY
    return (
        cycle,
        t,
        yd,
        yd1,
        y,
        y + 1e-6,
        yd1 - w * 2e-4,
        p1,
        p2,
        u,
        1,
        e,
        30.0 * e,
        900.0 * e,
        -0.3 * math.cos(w * t),
        0.1 * math.sin(w * t),
        NAN,
        NAN,
        NAN,
        lateness_us,
        compute_us,
        int(state),
        0,
        0,
        0,
        0,
        truth,
        math.nan,
        math.nan,
        0,
        0,
    )
