"""Force sine tracking through the daemon: the force laws as ``hild sim`` runs them, against the emulator.

Each run is the daemon's loop in lock-step with the emulator over the in-process virtual CAN bus (the way ``hild
sim`` runs it, on a simulated clock): configs/sim.toml with ``[reference] mode = "force"`` and a force
trajectory of the specimen scenario (1 kN +- 0.5 kN at 1 Hz and at 10 Hz), the law named by ``[control]
force_controller``, the specimen scenario as the emulated plant (its seeds). The error is the reference against
the specimen's *true* force (the load cell reads it with 5 N of noise), per cycle, from t = 2 s on (past the
rise and the soft start); also printed against the measured force.

Usage::

    python -m benchmarks.force_daemon [--seconds 6] [--seeds 1 2 3]
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from collections.abc import Sequence

import numpy as np

from hild.daemon.config import load_config
from hild.daemon.loop import Daemon

_channels = itertools.count()


def force_run(law: str, trajectory: str, seed: int, seconds: float) -> dict[str, float]:
    """One daemon run; the mean and largest |error| [N] against the true and the measured force."""
    from drivers.can_driver import CanDriver
    from drivers.codec import Protocol
    from hild.model.scenario import load_scenario
    from sim_target.emulator import Emulator
    from tests.fakeclock import FakeClock, stamped_bus

    cfg = load_config(
        "sim",
        {
            "can": {"channel": f"force-daemon-{next(_channels)}"},
            "realtime": {"sched_fifo": False, "mlockall": False},
            "loop": {"duration": seconds},
            "reference": {"mode": "force", "trajectory": trajectory, "scenario": "specimen", "soft_start": 0.2,
                          "autostart": True},
            "control": {"force_controller": law},
            "sim": {"scenario": "specimen"},
            "safety": {"force_max": 3500.0},
        },
    )  # fmt: skip
    protocol = Protocol.load(cfg.can.dbc)
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    bus = stamped_bus(lambda: clock.now, channel=cfg.can.channel, rx_queue_size=4096)
    emulator = Emulator(load_scenario(cfg.sim.scenario), bus, protocol, seed=seed)
    driver = CanDriver(cfg.can, protocol, rx_clock=lambda: clock.now * 1e-9)
    driver.open()
    daemon = Daemon(cfg, driver, plant=emulator, clock=clock, sleep=clock.sleep, install_signals=False)
    rows: list[tuple[float, float, float]] = []
    step = emulator.step
    plant = emulator._node.plant  # the truth (the load cell reads it with its noise)

    def stepped(now_ns: int) -> None:
        # before this cycle's read: the last cycle's measured force and the plant's force it read, this
        # cycle's reference (the pairs are aligned by one below)
        m = daemon.motion
        ref = m.reference.eval(m.t_ref(now_ns))[0] if m.force else math.nan
        rows.append((daemon.driver.measurement.force.f, plant.specimen_force(), ref))
        step(now_ns)

    emulator.step = stepped  # type: ignore[method-assign]
    try:
        report = daemon.run()
    finally:
        bus.shutdown()
    if report.fault != "NONE":
        raise SystemExit(f"{law} {trajectory} seed {seed}: {report.fault}: {report.reason}")
    a = np.array(rows)
    meas, truth, ref = a[1:, 0], a[1:, 1], a[:-1, 2]
    ok = np.isfinite(ref)
    skip = round(2.0 * cfg.loop.rate)
    et, em = (ref - truth)[ok][skip:], (ref - meas)[ok][skip:]
    return {"mu_true": float(np.abs(et).mean()), "max_true": float(np.abs(et).max()),
            "mu_measured": float(np.abs(em).mean())}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.force_daemon", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    args = ap.parse_args(argv)
    print("| force sine | law | seed | mean abs error, true [N] | max [N] | mean abs error, measured [N] |")
    print("|---|---|---|---|---|---|")
    for traj in ("sine1hz", "sine10hz"):
        means: dict[str, list[float]] = {}
        for law in ("pid-force", "eso-force"):
            for seed in args.seeds:
                r = force_run(law, traj, seed, args.seconds)
                means.setdefault(law, []).append(r["mu_true"])
                print(f"| {traj} | {law} | {seed} | {r['mu_true']:.2f} | {r['max_true']:.1f} | {r['mu_measured']:.2f} |")
        ratio = [p / e for p, e in zip(means["pid-force"], means["eso-force"], strict=True)]
        print(f"| {traj} | PID / ESO | | {min(ratio):.1f}x .. {max(ratio):.1f}x | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
