"""A test program in closed loop, and what its reference costs per call against a plain sine's.

Plays a program (default: the shipped ``configs/programs/demo.toml``) with a controller (default ESO-BSMC with
the tuned gains) on a scenario's plant (default ``realistic``: model mismatch, valve lag, load, noise) through
the offline simulation, and prints:

* the reference's largest step in position and velocity (and acceleration, jerk) at each segment boundary;
* the tracking error per top-level segment: mean |e| (the project's mu) and max |e| [mm];
* the end error at home [mm]: the last sample, and the mean of the last 0.2 s;
* the cost of ``ProgramReference.eval`` per call, as a ratio to ``Sine.eval`` measured in the same run
  (interleaved rounds, medians; the machine is noisy, so only the ratio is meant to be compared), over the
  whole program and inside each kind of segment.

Usage::

    python -m benchmarks.bench_program [--program PATH] [--scenario realistic] [--controller eso-bsmc]
                                       [--seed 1] [--rounds 400] [--calls 200] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hild.model.gains import load_gains
from hild.model.program import load_program
from hild.model.reference import ProgramReference
from hild.model.scenario import load_scenario
from hild.model.simulate import build_controller, closed_loop
from hild.model.trajectories import Sine, Trajectory

DEMO = Path(__file__).resolve().parents[1] / "configs" / "programs" / "demo.toml"


def eval_cost_ns(trajectory: Trajectory, times: list[float]) -> float:
    """Mean ns per ``eval`` over ``times`` (increasing, as the loop calls it); the timer is read twice."""
    ev = trajectory.eval
    clock = time.perf_counter_ns
    t0 = clock()
    for t in times:
        ev(t)
    return (clock() - t0) / len(times)


def cost_ratio(ref: ProgramReference, rounds: int, calls: int, rate: float) -> dict[str, float]:
    """Per-call cost of the program's eval and of a Sine's: ``rounds`` batches of ``calls`` consecutive loop
    periods each, the two interleaved (order alternating), the program's windows spread over its whole length.
    The median batch is the typical cost; the fastest batch is the least disturbed by other load."""
    sine = Sine(0.005, 1.0, 0.0)
    starts = np.linspace(0.0, max(0.0, ref.duration - calls / rate), rounds)
    prog_ns: list[float] = []
    sine_ns: list[float] = []
    for k, s0 in enumerate(starts.tolist()):
        times = [s0 + i / rate for i in range(calls)]
        fresh = ProgramReference(
            ref.pieces,
            ref.starts,
            program=ref.program,
            count=ref.count,
            home=ref.home,
            stop_velocity=ref.stop_velocity,
            acceleration=ref.acceleration,
        )
        fresh.eval(s0)  # the cursor positioned, as in a running loop
        if k % 2:
            prog_ns.append(eval_cost_ns(fresh, times))
            sine_ns.append(eval_cost_ns(sine, times))
        else:
            sine_ns.append(eval_cost_ns(sine, times))
            prog_ns.append(eval_cost_ns(fresh, times))
    p, s = statistics.median(prog_ns), statistics.median(sine_ns)
    return {
        "program_ns": p,
        "sine_ns": s,
        "ratio": p / s,
        "program_min_ns": min(prog_ns),
        "sine_min_ns": min(sine_ns),
        "ratio_min": min(prog_ns) / min(sine_ns),
    }


def cost_by_kind(ref: ProgramReference, rounds: int, calls: int, rate: float) -> dict[str, dict[str, float]]:
    """The median per-call cost inside each kind of segment (the last word of its label: hold, ramp, sine,
    drive, ...) as a ratio to Sine.eval, interleaved batch by batch as in :func:`cost_ratio`."""
    sine = Sine(0.005, 1.0, 0.0)
    kinds: dict[str, list[tuple[float, float]]] = {}
    for piece, t0 in zip(ref.pieces, ref.starts, strict=True):
        kind = piece.label.rsplit("(", 1)[-1].rstrip(")")
        kinds.setdefault(kind, []).append((t0, piece.duration))
    out: dict[str, dict[str, float]] = {}
    for kind, spans in kinds.items():
        prog_ns: list[float] = []
        sine_ns: list[float] = []
        for k in range(rounds):
            t0, dur = spans[k % len(spans)]
            n = max(1, min(calls, int(dur * rate)))
            times = [t0 + i * dur / (n + 1) for i in range(1, n + 1)]
            ref.eval(times[0])
            if k % 2:
                prog_ns.append(eval_cost_ns(ref, times))
                sine_ns.append(eval_cost_ns(sine, times))
            else:
                sine_ns.append(eval_cost_ns(sine, times))
                prog_ns.append(eval_cost_ns(ref, times))
        p, q = statistics.median(prog_ns), statistics.median(sine_ns)
        out[kind] = {"program_ns": p, "sine_ns": q, "ratio": p / q}
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    scenario = load_scenario(args.scenario)
    gains = load_gains(args.gains)
    rate = scenario.rate
    program = load_program(str(args.program))
    ref = program.compile(scenario.initial_position, rate)
    steps = [
        {"t": t, "from": a, "to": b, "dy_m": d[0], "dy1_m_s": d[1], "dy2_m_s2": d[2], "dy3_m_s3": d[3]}
        for t, a, b, d in ref.boundary_steps()
    ]
    ctrl = build_controller(args.controller, gains, scenario, rate)
    res = closed_loop(scenario, ref, ctrl, seed=args.seed, rate=rate, duration=ref.duration + 1.0, record=True)
    assert res.traces is not None
    tr = res.traces
    err = np.abs(tr.y - tr.yd) * 1e3
    segments = []
    for index, label, a, b in ref.segment_spans():
        m = (tr.t >= a) & (tr.t < b)
        segments.append(
            {"segment": index, "name": label, "start_s": a, "end_s": b, "mu_mm": float(np.mean(err[m])),
             "max_mm": float(np.max(err[m]))}
        )  # fmt: skip
    home = program.header.home
    end = {"last_mm": float((tr.y[-1] - home) * 1e3), "mean_last_0.2s_mm": float(np.mean(tr.y[-200:] - home) * 1e3)}
    return {
        "program": str(args.program),
        "scenario": scenario.name,
        "controller": args.controller,
        "gains": gains.name,
        "seed": args.seed,
        "duration_s": ref.duration,
        "boundaries": steps,
        "segments": segments,
        "end_at_home": end,
        "eval_cost": cost_ratio(ref, args.rounds, args.calls, rate),
        "eval_cost_by_kind": cost_by_kind(ref, max(2, args.rounds // 4), args.calls, rate),
    }


class SimClock:
    """The loop's clock on simulated time: a read costs 2 us, a sleep moves it on (no real time involved)."""

    def __init__(self) -> None:
        self.now = 10**12

    def __call__(self) -> int:
        self.now += 2_000
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0, round(seconds * 1e9))


def in_loop(args: argparse.Namespace) -> dict[str, Any]:
    """The same program through the daemon (``hild sim --program``: the embedded emulator, every frame over the
    virtual bus) on a simulated clock; tracking against the emulator's truth, per segment of the program."""
    from hild.app.embedded import simulate_in_loop
    from hild.app.programs import checked_program
    from hild.daemon.config import load_config

    cfg = load_config(
        "sim",
        {
            "loop": {"duration": 0.0},
            "realtime": {"sched_fifo": False, "mlockall": False},
            "control": {"controller": args.controller, "gains": args.gains, "model": args.scenario},
            "reference": {"scenario": args.scenario},
            "sim": {"scenario": args.scenario},
            "can": {"channel": "bench-program"},
            "rig": {"programs_dir": str(Path(args.program).resolve().parent)},  # the daemon reads only there
        },
    )
    scenario = load_scenario(args.scenario)
    run = checked_program(cfg, str(args.program), start=scenario.initial_position)
    clock = SimClock()
    sim = simulate_in_loop(cfg, scenario, seed=args.seed, program=run, clock=clock, sleep=clock.sleep)
    rows = sim.rows
    active = np.flatnonzero(np.isfinite(rows["yd"]))
    t0 = float(rows["t"][active[0]])
    tau = rows["t"] - t0
    err = np.abs(rows["truth_y"] - rows["yd"]) * 1e3
    segments = []
    for index, label, a, b in run.reference.segment_spans():
        m = np.isfinite(rows["yd"]) & (tau >= a) & (tau < b)
        segments.append(
            {"segment": index, "name": label, "start_s": a, "end_s": b, "mu_mm": float(np.mean(err[m])),
             "max_mm": float(np.max(err[m]))}
        )  # fmt: skip
    yd = rows["yd"][active]
    home = run.reference.home
    last = rows["truth_y"][active[tau[active] >= run.reference.duration]]  # at rest at home, before READY
    return {
        "events": [f"{e['t_s']:.3f} s {e['from']} -> {e['to']} {e['reason']}" for e in sim.report.events],
        "cycles": sim.report.cycles,
        "largest_step_per_cycle": {
            "dy_m": float(np.max(np.abs(np.diff(yd)))),
            "dy1_m_s": float(np.max(np.abs(np.diff(rows["yd1"][active])))),
        },
        "segments": segments,
        "end_at_home": {
            "last_mm": float((rows["truth_y"][active[-1]] - home) * 1e3),
            "max_at_rest_mm": float(np.max(np.abs(last - home)) * 1e3) if last.size else float("nan"),
        },
        "final": sim.report.final_state,
        "fault": sim.report.fault,
    }


def report_in_loop(out: dict[str, Any]) -> str:
    lines = ["", "through the daemon (hild sim --program, embedded emulator, simulated clock):"]
    lines += [f"  {e}" for e in out["events"]]
    s = out["largest_step_per_cycle"]
    lines.append(f"  largest change of the reference in one cycle: y {s['dy_m']:.2e} m, y' {s['dy1_m_s']:.2e} m/s")
    for g in out["segments"]:
        lines.append(
            f"  {g['segment'] + 1:>2}  {g['name']:<24} {g['start_s']:7.2f}-{g['end_s']:6.2f} s  "
            f"mu {g['mu_mm']:.4f} mm  max {g['max_mm']:.4f} mm"
        )
    e = out["end_at_home"]
    lines.append(
        f"  end at home: last controlled sample {e['last_mm']:+.4f} mm; largest |y - home| at rest after the program "
        f"{e['max_at_rest_mm']:.4f} mm"
    )
    return "\n".join(lines)


def report(out: dict[str, Any]) -> str:
    lines = [
        f"program {out['program']} on {out['scenario']}, {out['controller']} ({out['gains']}), seed {out['seed']}, "
        f"{out['duration_s']:.2f} s",
        "",
        "largest reference step at each boundary (|after - before|):",
        f"  {'t [s]':>8}  {'y [m]':>9}  {'y1 [m/s]':>9}  {'y2 [m/s2]':>9}  {'y3 [m/s3]':>9}  boundary",
    ]
    for s in out["boundaries"]:
        lines.append(
            f"  {s['t']:8.3f}  {s['dy_m']:9.2e}  {s['dy1_m_s']:9.2e}  {s['dy2_m_s2']:9.2e}  {s['dy3_m_s3']:9.2e}  "
            f"{s['from']} -> {s['to']}"
        )
    worst = max((max(s["dy_m"], s["dy1_m_s"]) for s in out["boundaries"]), default=0.0)
    lines += ["", f"largest step in position or velocity over all boundaries: {worst:.2e}", ""]
    lines.append("tracking error per segment:")
    for s in out["segments"]:
        lines.append(
            f"  {s['segment'] + 1:>2}  {s['name']:<24} {s['start_s']:7.2f}-{s['end_s']:6.2f} s  "
            f"mu {s['mu_mm']:.4f} mm  max {s['max_mm']:.4f} mm"
        )
    e = out["end_at_home"]
    lines += [
        "",
        f"end at home: last sample {e['last_mm']:+.4f} mm, mean of the last 0.2 s {e['mean_last_0.2s_mm']:+.4f} mm",
        "",
    ]
    c = out["eval_cost"]
    lines.append(
        f"eval per call (same run, interleaved): median batch program {c['program_ns']:.0f} ns / Sine "
        f"{c['sine_ns']:.0f} ns = ratio {c['ratio']:.2f}; fastest batch {c['program_min_ns']:.0f} / "
        f"{c['sine_min_ns']:.0f} ns = ratio {c['ratio_min']:.2f}"
    )
    for kind, k in out["eval_cost_by_kind"].items():
        lines.append(
            f"  inside {kind:<9} program {k['program_ns']:6.0f} ns / Sine {k['sine_ns']:4.0f} ns = "
            f"ratio {k['ratio']:.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--program", type=Path, default=DEMO)
    ap.add_argument("--scenario", default="realistic")
    ap.add_argument("--gains", default="tuned")
    ap.add_argument("--controller", default="eso-bsmc")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=400)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--in-loop", action="store_true", help="also play it through the daemon on a simulated clock")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.calls < 1:
        ap.error("--rounds and --calls must be >= 1")
    out = run(args)
    print(report(out))
    if args.in_loop:
        out["in_loop"] = in_loop(args)
        print(report_in_loop(out["in_loop"]))
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
