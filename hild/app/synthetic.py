"""A synthetic rig: the daemon's paced loop writing plausible rows and publishing them, to try ``hild view``.

It paces on the daemon's own :class:`~hild.daemon.timing.Ticker` (absolute deadlines, sleep to
``deadline - margin`` then spin, skip missed deadlines, never catch up) with a
:class:`~hild.daemon.loopstats.CycleRecorder`, and publishes through the real
:class:`~hild.telemetry.publisher.TelemetryPublisher`, so ``hild view`` can be tried without a rig::

    python -m hild.app.synthetic --rig demo --duration 30 [--plant]
    hild view --rig demo      # or: python -m hild.telemetry.view --rig demo
"""

from __future__ import annotations

import argparse
import time

from hild.daemon.loopstats import CycleRecorder, percentiles
from hild.daemon.timing import Ticker
from hild.host.gcpolicy import LoopGc
from hild.host.rt import default_syscalls, set_timer_slack
from hild.telemetry.config import DEFAULT_LISTEN, TelemetryConfig
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.synthetic import PlantRig, calibrate_work, spin_work, synthetic_row


def main(argv: list[str] | None = None) -> int:
    """Run a synthetic rig publishing over Zenoh (``python -m hild.app.synthetic --help``)."""
    p = argparse.ArgumentParser(prog="python -m hild.app.synthetic", description=main.__doc__)
    p.add_argument("--rig", default="demo")
    p.add_argument("--duration", type=float, default=10.0, help="seconds (default 10)")
    p.add_argument("--rate", type=float, default=1000.0, help="cycles per second (default 1000)")
    p.add_argument("--listen", action="append", help=f"Zenoh listen endpoint (default {DEFAULT_LISTEN[0]})")
    p.add_argument("--connect", action="append", default=[], help="Zenoh connect endpoint (repeatable)")
    p.add_argument("--work-us", type=float, default=30.0, help="float work per cycle (default 30 us)")
    p.add_argument("--plant", action="store_true", help="close the loop on the plant model (ESO-BSMC law)")
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before starting (default: start at once)",
    )
    a = p.parse_args(argv)
    if not (a.duration > 0 and 1.0 <= a.rate <= 10_000.0):
        p.error(f"--duration {a.duration} must be > 0 and --rate {a.rate} in [1, 10000] Hz")
    cfg = TelemetryConfig(rig=a.rig, listen=tuple(a.listen or DEFAULT_LISTEN), connect=tuple(a.connect))
    ring = TelemetryRing(cfg.ring_cycles)
    pub = TelemetryPublisher(cfg, ring)
    pub.set_info({"producer": "synthetic", "plant": bool(a.plant), "rate_hz": a.rate})
    rig = PlantRig(1.0 / a.rate) if a.plant else None
    n_work = 0 if rig else calibrate_work(a.work_us)
    make_row = rig.row if rig else synthetic_row
    write, service, clock = ring.write_values, pub.service, time.perf_counter_ns
    status_every = max(1, round(a.rate / cfg.status_rate))
    t_wait = time.monotonic() + a.wait_subscriber
    while time.monotonic() < t_wait and not pub.has_subscribers():
        time.sleep(0.02)
    pub.event("state", "synthetic producer started", state="ACTIVE", previous="READY")
    period_ns = round(1e9 / a.rate)
    deadlines = int(a.duration * 1e9 / period_ns)
    recorder = CycleRecorder(deadlines + 1)
    ticker = Ticker(period_ns, recorder=recorder)
    set_timer_slack(1, default_syscalls())
    with LoopGc("freeze+disable"):
        ticker.start()
        while (tick := ticker.wait()).index < deadlines:
            c0 = clock()
            spin_work(n_work)
            cycle = tick.index
            write(*make_row(cycle, cycle * period_ns * 1e-9, tick.lateness_ns * 1e-3, (clock() - c0) * 1e-3))
            if cycle % status_every == 0:
                pub.status({"state": "ACTIVE", "fault": "NONE", "cycles": cycle})
            service()
        ticker.stop()
    cycles = ring.written  # the last wait only found the run over: no row after it
    pub.event("state", f"synthetic producer done after {cycles} cycles", state="STOPPED", previous="ACTIVE")
    pub.close()
    q = percentiles(recorder.lateness()[:-1]).scaled(1e-3)
    print(f"{a.rig}: {cycles} cycles, {ticker.skipped} overruns, lateness {q} us, sent {pub.stats()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
