"""The loop's cost of peak/valley compensation and a program's events: the same sine program with them on and off,
side by side in one run.

    python -m benchmarks.bench_cyclic [--seconds 40] [--chunk 5] [--controller pid] [--json PATH]

Both variants play a 0.5 mm, 10 Hz sine (after a 0.2 s hold) through the daemon in real time (``hild sim``'s
embedded emulator in lock-step on the virtual bus, :func:`hild.app.embedded.simulate_in_loop`), in interleaved
chunks whose order alternates round by round, so the host's drifting noise falls on both alike:

* ``off``: the sine as written;
* ``on``: the same sine with ``compensate`` and two events (a peak drift of 500 % that stops, a mark at 999
  cycles: checked every cycle, neither fires in a chunk);
* ``stiff`` (with ``--stiffness``): ``on`` with a stiffness drop of 99 % that stops in place of the mark, so the
  hot path also keeps the load cell's extremes each cycle (the ratio stiff/on is that cost alone).

Reported: the cycle compute time (drain to telemetry row, what the loop's deadline depends on; the rare path that
refines the turning points and updates the compensator runs after the write and is in the lateness of the next
wake-up) p50/p99 of each and their ratios on/off, pooled and as the median of the per-round ratios, and the
wake-up lateness p99 ratio (and stiff/on likewise).
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import sys
import time
from typing import Any

from benchmarks.harness import parser, write_json
from hild.app.embedded import simulate_in_loop
from hild.daemon.config import load_config
from hild.daemon.operation import ProgramRun
from hild.host.loopstats import percentiles
from hild.model.program import program_from_dict
from hild.model.program_check import check_program, program_limits
from hild.model.scenario import load_scenario

SINE = {"type": "sine", "amplitude": 0.0005, "frequency": 10.0, "cycles": 1000}
ON = {
    "compensate": {"max_factor": 1.5, "mean_bound": 0.2, "max_step": 0.2, "mean_gain": 1.0},
    "events": [
        {"peak_drift": 500.0, "after": 20, "action": "stop", "name": "drift"},
        {"cycles": 999, "action": "mark", "name": "late"},
    ],
}
STIFF = {**ON, "events": [ON["events"][0], {"stiffness_drop": 99.0, "after": 20, "action": "stop", "name": "k"}]}
VARIANTS = {"off": {}, "on": ON, "stiff": STIFF}


def program(cfg: Any, variant: str) -> ProgramRun:
    seg = {**SINE, **VARIANTS[variant]}
    raw = {"program": {"name": "bench-cyclic"}, "segments": [{"type": "hold", "seconds": 0.2}, seg]}
    ref = program_from_dict(raw).compile(start=0.0, rate=cfg.loop.rate)
    check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate)
    return ProgramRun("bench-cyclic", ref, source="bench")


def chunk(controller: str, seconds: float, variant: str, k: int) -> dict[str, Any]:
    cfg = load_config(
        "sim",
        {
            "loop": {"duration": seconds},
            "can": {"channel": f"bench-cyclic-{k}-{variant}"},
            "control": {"controller": controller},
        },
    )
    sim = simulate_in_loop(cfg, load_scenario(cfg.sim.scenario), program=program(cfg, variant))
    status = sim.report
    return {"compute": sim.compute_ns, "lateness": sim.lateness_ns, "cycles": status.cycles, "fault": status.fault}


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--seconds", type=float, default=40.0, help="total per variant")
    ap.add_argument("--chunk", type=float, default=5.0, help="seconds per interleaved chunk")
    ap.add_argument("--controller", default="pid", choices=("pid", "backstepping", "eso-bsmc"))
    ap.add_argument("--stiffness", action="store_true", help="a third variant with a stiffness_drop event")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    rounds = max(1, round(args.seconds / args.chunk))
    names = ("off", "on", "stiff") if args.stiffness else ("off", "on")
    pooled: dict[str, dict[str, list[int]]] = {v: {"compute": [], "lateness": []} for v in names}
    ratios: dict[str, list[float]] = {"compute_p50": [], "compute_p99": [], "stiff_on_p50": [], "stiff_on_p99": []}
    faults = []
    t0 = time.monotonic()
    for k in range(rounds):
        got = {}
        for name in names[k % len(names):] + names[: k % len(names)]:  # the order rotates round by round
            r = chunk(args.controller, args.chunk, name, k)
            got[name] = r
            pooled[name]["compute"] += r["compute"]
            pooled[name]["lateness"] += r["lateness"]
            faults.append(r["fault"])
        a, b = percentiles(got["on"]["compute"]), percentiles(got["off"]["compute"])
        ratios["compute_p50"].append(a.p50 / b.p50)
        ratios["compute_p99"].append(a.p99 / b.p99)
        if "stiff" in got:
            c = percentiles(got["stiff"]["compute"])
            ratios["stiff_on_p50"].append(c.p50 / a.p50)
            ratios["stiff_on_p99"].append(c.p99 / a.p99)
        print(
            f"round {k + 1}/{rounds}: compute p99 on {a.p99 / 1e3:.1f} us, off {b.p99 / 1e3:.1f} us "
            f"({time.monotonic() - t0:.0f} s)",
            file=sys.stderr,
        )
    out: dict[str, Any] = {"controller": args.controller, "seconds_each": rounds * args.chunk, "rounds": rounds}
    for name in names:
        c, lat = percentiles(pooled[name]["compute"]), percentiles(pooled[name]["lateness"])
        out[name] = {
            "cycles": len(pooled[name]["compute"]),
            "compute_p50_us": c.p50 / 1e3,
            "compute_p99_us": c.p99 / 1e3,
            "lateness_p99_us": lat.p99 / 1e3,
        }
    on, off = out["on"], out["off"]
    out["ratio"] = {
        "compute_p50": on["compute_p50_us"] / off["compute_p50_us"],
        "compute_p99": on["compute_p99_us"] / off["compute_p99_us"],
        "lateness_p99": max(on["lateness_p99_us"], 1.0) / max(off["lateness_p99_us"], 1.0),
    }
    if "stiff" in out:
        st = out["stiff"]
        out["ratio_stiff_on"] = {
            "compute_p50": st["compute_p50_us"] / on["compute_p50_us"],
            "compute_p99": st["compute_p99_us"] / on["compute_p99_us"],
            "lateness_p99": max(st["lateness_p99_us"], 1.0) / max(on["lateness_p99_us"], 1.0),
        }
    out["ratio_median_of_rounds"] = {k: statistics.median(v) for k, v in ratios.items() if v}
    out["faults"] = sorted(set(map(str, faults)))
    print(f"{'variant':<9}{'cycles':>8}{'compute p50':>13}{'p99':>8}{'lateness p99':>14}  [us]")
    for name in names:
        r = out[name]
        print(
            f"{name:<9}{r['cycles']:>8}{r['compute_p50_us']:>13.1f}{r['compute_p99_us']:>8.1f}"
            f"{r['lateness_p99_us']:>14.1f}"
        )
    ratio, med = out["ratio"], out["ratio_median_of_rounds"]
    print(
        f"on/off: compute p50 {ratio['compute_p50']:.3f}, p99 {ratio['compute_p99']:.3f} (median of {rounds} "
        f"rounds: {med['compute_p50']:.3f}, {med['compute_p99']:.3f}); lateness p99 {ratio['lateness_p99']:.3f}; "
        f"faults {out['faults']}"
    )
    if "stiff" in out:
        sr = out["ratio_stiff_on"]
        print(
            f"stiff/on: compute p50 {sr['compute_p50']:.3f}, p99 {sr['compute_p99']:.3f} (median of {rounds} rounds: "
            f"{med['stiff_on_p50']:.3f}, {med['stiff_on_p99']:.3f}); lateness p99 {sr['lateness_p99']:.3f}"
        )
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
