"""A synthetic rig: the daemon's paced loop writing plausible rows and publishing them, to try ``hild view``.

It paces on the daemon's own :class:`~hild.host.timing.Ticker` (absolute deadlines, sleep to
``deadline - margin`` then spin, skip missed deadlines, never catch up) with a
:class:`~hild.host.loopstats.CycleRecorder`, and publishes through the real
:class:`~hild.telemetry.publisher.TelemetryPublisher`, so ``hild view`` can be tried without a rig::

    python -m hild.app.synthetic --rig demo --duration 30 [--plant]
    hild view --rig demo      # or: python -m hild.telemetry.view --rig demo
"""

from __future__ import annotations

import argparse
import random
import time

from hild.host.gcpolicy import LoopGc
from hild.host.loopstats import CycleRecorder, percentiles
from hild.host.rt import default_syscalls, set_timer_slack
from hild.host.timing import Ticker
from hild.model.controllers.eso_bsmc import EsoBsmc, EsoBsmcGains
from hild.model.params import PlantParams
from hild.model.plant import Plant
from hild.model.trajectories import Square
from hild.telemetry.config import DEFAULT_LISTEN, TelemetryConfig
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.schema import LoopState
from hild.telemetry.synthetic import NAN, calibrate_work, spin_work, synthetic_row


class PlantRig:
    """A closed loop on the plant model: the ESO-BSMC law tracks a 10 mm, 0.5 Hz filtered square wave.

    The plant (:class:`hild.model.plant.Plant`, nominal parameters) is stepped in lock step, one period after each
    command; the position sensor has 0.04 mm of Gaussian noise. ``gains`` are ESO-BSMC's k1, k2, k3 [1/s],
    omega_o1, omega_o2 [rad/s].
    """

    def __init__(self, ts: float, gains: tuple[float, ...] = (80.0, 80.0, 80.0, 100.0, 600.0), seed: int = 1):
        p = PlantParams()
        self.plant = Plant(p)
        self.ctrl = EsoBsmc(EsoBsmcGains(*gains), p, ts)
        self.ref = Square(amplitude=0.01, frequency=0.5, prefilter=20.0).eval
        self.ts, self.u_max = ts, float(p.u_max)
        self.rng = random.Random(seed)
        self.overruns = 0

    def row(self, cycle: int, t: float, lateness_us: float, compute_us: float) -> tuple[float, ...]:
        """Measure, control, step the plant one period; return the cycle's row."""
        plant, ctrl = self.plant, self.ctrl
        y = plant.y + self.rng.gauss(0.0, 4e-5)
        p1, p2 = plant.chamber_pressures()
        yd, yd1, yd2, yd3 = self.ref(t)
        u = ctrl.step(y, p1 - p2, yd, yd1, yd2, yd3)
        sent = min(self.u_max, max(-self.u_max, u))
        if sent != u:
            ctrl.applied(sent)
        truth = plant.y
        plant.step(sent, 0.0, self.ts, 2)
        return (
            cycle, t, yd, yd1, y, NAN, ctrl.v_hat, p1, p2, sent, 1, ctrl.s1, ctrl.s2, ctrl.s3,
            ctrl.d2_hat, ctrl.d3_hat, NAN, NAN, NAN, lateness_us, compute_us, int(LoopState.ACTIVE), 0,
            self.overruns, 0, 0, truth, NAN, NAN, 0, 0,
        )  # fmt: skip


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
