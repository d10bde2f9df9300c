"""Fault to safe state: for every injected fault, the cycles from the fault to the first null command on the bus.

    python -m benchmarks.bench_faults [--json PATH]

Each fault is injected by the plant emulator 1 s into a run of the daemon (configs/sim.toml, lock-step, ESO-BSMC
on the realistic sine) on a simulated clock, so the figures are exact cycle counts, the same on any host.
"""

from __future__ import annotations

import logging
import sys

import numpy as np

from benchmarks.harness import parser, write_json
from hild.model.plant import LoadProfile
from hild.model.scenario import FaultSpec, load_scenario
from tests.daemon_support import run_sim, sim_config

AT = 1.0

CASES = [
    ("sensor silent (position)", FaultSpec("silent", "position", at=AT), None, {}),
    ("sensor silent (pressure)", FaultSpec("silent", "pressure", at=AT), None, {}),
    ("frozen counter (position)", FaultSpec("freeze", "position", at=AT), None, {}),
    ("bad CRC burst (all, 50 ms)", FaultSpec("corrupt_crc", "all", at=AT, duration=0.05), None, {}),
    ("wrong DLC (pressure, 50 ms)", FaultSpec("wrong_dlc", "pressure", at=AT, duration=0.05), None, {}),
    ("bus-off", FaultSpec("bus_off", "all", at=AT, duration=0.05), None, {}),
    ("error-passive", FaultSpec("error_frames", "all", at=AT, duration=0.05), None, {}),
    ("position limit (60 mm offset)", FaultSpec("offset", "position", at=AT, value=0.06), None, {}),
    (
        "following error (5 kN load)",
        None,
        LoadProfile(0.0, 0.0, ((AT, 5000.0),)),
        {"following_error": 0.002, "pressure_max": 20e6},
    ),
    ("pressure limit (5 kN load)", None, LoadProfile(0.0, 0.0, ((AT, 5000.0),)), {}),
    ("amplifier watchdog (commands lost)", "cut", None, {}),
]


def cut_commands(daemon, now_ns):
    """From AT on, the daemon's command frames no longer reach the bus (a broken TX path)."""
    bus = daemon.driver._bus
    if not hasattr(bus, "real_send"):
        bus.real_send = bus.send
        bus.cut = False
        bus.send = lambda msg, timeout=None: (
            None if bus.cut and msg.arbitration_id == 0x100 else bus.real_send(msg, timeout)
        )
    bus.cut = now_ns - daemon.ticker.origin_ns >= AT * 1e9


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.CRITICAL)
    base = load_scenario("realistic")
    rows = []
    for name, fault, load, safety in CASES:
        cfg = sim_config(loop={"duration": 1.6}, safety=safety)
        sc = base.with_overrides(load=load) if load is not None else base
        if fault == "cut":
            run = run_sim(cfg, scenario=sc, on_cycle=cut_commands)
        else:
            run = run_sim(cfg, faults=(fault,) if fault else (), scenario=sc)
        r = run.rows
        start = round(AT * cfg.loop.rate)
        off = np.flatnonzero((r["cycle"] >= start) & (r["enable"] == 0) & (r["u"] == 0.0))
        latency = int(r["cycle"][off[0]]) - start if off.size else None
        rows.append({"fault": name, "trip": run.report.fault, "cycles_to_null": latency, "reason": run.report.reason})
    w = max(len(r["fault"]) for r in rows)
    print(f"{'injected fault':<{w}}  {'latched fault':<18} {'cycles':>6}  reason")
    for r in rows:
        print(f"{r['fault']:<{w}}  {r['trip']:<18} {r['cycles_to_null']!s:>6}  {r['reason']}")
    if args.json:
        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
