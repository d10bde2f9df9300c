"""A synthetic telemetry producer: a paced loop that writes plausible rows, for demos, tests and benchmarks.

It paces like the daemon (absolute deadlines, sleep to ``deadline - margin`` then spin on
``perf_counter_ns``, skip missed deadlines, never catch up) and publishes through the real
:class:`~hild.telemetry.publisher.TelemetryPublisher`, so ``hild view`` can be tried without a rig::

    python -m hild.telemetry.synthetic --rig demo --duration 30
    hild view --rig demo
"""

from __future__ import annotations

import argparse
import gc
import math
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass

from hild.telemetry.schema import LoopState

NAN = math.nan


def synthetic_row(
    cycle: int, t: float, lateness_us: float = 0.0, compute_us: float = 0.0
) -> tuple[float, ...]:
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
    )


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


def main(argv: list[str] | None = None) -> int:
    """Run a synthetic rig publishing over Zenoh (``python -m hild.telemetry.synthetic --help``)."""
    from hild.telemetry.config import DEFAULT_LISTEN, TelemetryConfig
    from hild.telemetry.publisher import TelemetryPublisher
    from hild.telemetry.ring import TelemetryRing

    p = argparse.ArgumentParser(prog="python -m hild.telemetry.synthetic", description=main.__doc__)
    p.add_argument("--rig", default="demo")
    p.add_argument("--duration", type=float, default=10.0, help="seconds (default 10)")
    p.add_argument("--rate", type=float, default=1000.0, help="cycles per second (default 1000)")
    p.add_argument("--listen", action="append", help=f"Zenoh listen endpoint (default {DEFAULT_LISTEN[0]})")
    p.add_argument("--connect", action="append", default=[], help="Zenoh connect endpoint (repeatable)")
    p.add_argument("--work-us", type=float, default=30.0, help="float work per cycle (default 30 us)")
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before starting (default: start at once)",
    )
    a = p.parse_args(argv)
    cfg = TelemetryConfig(rig=a.rig, listen=tuple(a.listen or DEFAULT_LISTEN), connect=tuple(a.connect))
    ring = TelemetryRing(cfg.ring_cycles)
    pub = TelemetryPublisher(cfg, ring)
    n_work = calibrate_work(a.work_us)
    write, service = ring.write, pub.service
    t_wait = time.monotonic() + a.wait_subscriber
    while time.monotonic() < t_wait and not pub.has_subscribers():
        time.sleep(0.02)

    def body(cycle: int, t: float, late_us: float) -> None:
        spin_work(n_work)
        write(*synthetic_row(cycle, t, late_us, 0.0))
        service()

    set_timer_slack_ns(1)
    gc.collect()
    gc.freeze()
    gc.disable()
    stats = paced_loop(a.duration, body, period_ns=round(1e9 / a.rate))
    gc.enable()
    pub.close()
    q = quantiles_us(stats.lateness_us)
    print(f"{a.rig}: {stats.cycles} cycles, {stats.overruns} overruns, lateness {q} us, sent {pub.stats()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
