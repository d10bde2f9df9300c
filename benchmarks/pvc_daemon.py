"""Peak/valley compensation through the daemon: a sine program played with and without ``compensate``, the error
of the true position's peaks and valleys per cycle.

    python -m benchmarks.pvc_daemon [--cycles 30] [--noise] [--amplitude 0.0005] [--frequency 10]
                                    [--step T:N] [--drift PCT] [--after N] [--only off|on] [--seed 1]

The program (a 0.5 s hold, then the sine for ``--cycles`` cycles, then a 0.5 s hold) is compiled and checked for
the shipped sim config with PID (tuned) and played by the daemon against the embedded emulator on the simulated
clock (``tests/daemon_support.run_sim``: the real loop, bus and rare path, as fast as it computes), on the
``realistic`` plant with its noise off unless ``--noise``. ``--step T:N`` adds a load step of N newtons at T s;
``--drift PCT`` gives the compensated sine a ``peak_drift = PCT`` event (from cycle ``--after``, default 20) that
stops the test. A
noise-free detector on the emulator's true position, fed every cycle, gives each cycle's peak and valley; the
error is (P - P*)/a* and (V - V*)/a* in %, for the cycles after the fade-in and before the fade-out. Printed:
the errors at chosen cycles, the first cycle from which every one is within 0.5 %, the mean and spread per block
of cycles, and where a drift event stopped the test.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
from collections.abc import Sequence
from typing import Any

from benchmarks.harness import parser
from hild.daemon.commands import Mailbox
from hild.daemon.operation import ProgramRun
from hild.model.peakvalley import PeakValleyDetector
from hild.model.program import program_from_dict
from hild.model.program_check import check_program, program_limits
from hild.model.scenario import Noise, load_scenario
from tests.daemon_support import run_sim, sim_config

TABLE = {"max_factor": 1.5, "mean_bound": 0.2, "max_step": 0.2, "mean_gain": 1.0}
HOLD_S = 0.5
SHOWN = (1, 3, 5, 10, 15, 20, 25, 30, 50, 100, 1000, 5000, 9000, 10000)


def play(args: Any, compensate: bool) -> dict[str, Any]:
    a, f = args.amplitude, args.frequency
    seg: dict[str, Any] = {"type": "sine", "amplitude": a, "frequency": f, "cycles": args.cycles}
    if compensate:
        seg["compensate"] = TABLE
        if args.drift:
            seg["events"] = [{"peak_drift": args.drift, "after": args.after, "action": "stop", "name": "drift"}]
    raw = {"program": {"name": "pvc"}, "segments": [{"type": "hold", "seconds": HOLD_S}, seg,
                                                    {"type": "hold", "seconds": HOLD_S}]}  # fmt: skip
    cfg = sim_config(loop={"duration": 0.0}, control={"controller": "pid"})
    ref = program_from_dict(raw).compile(start=0.0, rate=cfg.loop.rate)
    check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate)
    sc = load_scenario("realistic")
    if not args.noise:
        sc = dataclasses.replace(sc, noise=Noise(position=0.0, input=0.0, pressure=0.0))
    if args.step:
        t, n = (float(x) for x in args.step.split(":"))
        sc = dataclasses.replace(sc, load=dataclasses.replace(sc.load, steps=((*sc.load.steps, (t, n)))))
    det = PeakValleyDetector(0.05 * a, fit=2)
    cycles: list[tuple[float, float, float]] = []  # (t_peak, peak error %, valley error %)
    entry: list[float] = []
    events: list[dict[str, Any]] = []

    def hook(daemon: Any, now_ns: int) -> None:
        if not daemon.operator.listeners:
            daemon.operator.listeners.append(events.append)
        if daemon.supervisor.state.name == "FAULT":  # a fault ends the run (reported below), not the wait
            daemon.request_stop()
        m = daemon.motion
        if not entry and m.controlling:
            entry.append(m.t0_ns * 1e-9)
            entry.append((m.t0_ns - daemon.ticker.origin_ns) * 1e-9)  # on the run's time axis (events' t_s)
        if det.update(now_ns * 1e-9, daemon.plant.truth.y):
            cycles.append((det.t_peak, (det.peak - a) / a * 100.0, (det.valley + a) / a * 100.0))

    run = run_sim(cfg, scenario=sc, on_cycle=hook, mailbox=Mailbox(), stop_when_done=True, seed=args.seed,
                  armed=ProgramRun("pvc", ref, source="bench"), spy=False)  # fmt: skip
    if run.report.fault != "NONE":
        raise SystemExit(f"the run faulted: {run.report.fault} {run.report.reason}")
    blend = 1.0 / f
    t0 = entry[0] + HOLD_S
    kept = [(p, v) for tp, p, v in cycles if t0 + blend <= tp <= t0 + args.cycles / f - blend]
    stop = next((e for e in events if e["event"] == "program" and e.get("action") == "stop"), None)
    return {"cycles": kept, "stop": stop, "t_sine": entry[1] + HOLD_S}


def settled(worst: Sequence[float], band: float = 0.5) -> int | None:
    last_bad = max((i for i, w in enumerate(worst) if w > band), default=-1)
    return last_bad + 2 if last_bad + 1 < len(worst) else None


def main(argv: Sequence[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--cycles", type=int, default=30)
    ap.add_argument("--noise", action="store_true", help="the realistic scenario's noise on")
    ap.add_argument("--amplitude", type=float, default=0.0005)
    ap.add_argument("--frequency", type=float, default=10.0)
    ap.add_argument("--step", default="", help="an extra load step T:N (s, N)")
    ap.add_argument("--drift", type=float, default=0.0, help="a peak_drift stop event on the compensated sine [%%]")
    ap.add_argument("--after", type=int, default=20, help="the drift event's reference cycle")
    ap.add_argument("--only", choices=("off", "on"), help="one of the two runs")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    runs = {name: play(args, name == "on") for name in ("off", "on") if args.only in (None, name)}
    n = min(len(r["cycles"]) for r in runs.values())
    shown = [c for c in SHOWN if c <= n]
    print(f"PID, {args.frequency:g} Hz, {args.amplitude * 1e3:g} mm, realistic (noise {'on' if args.noise else 'off'}),"
          f" seed {args.seed}; true peak/valley error, % of the amplitude")  # fmt: skip
    print("| PVC | " + " | ".join(f"c{c}" for c in shown) + " | within 0.5 % from |")
    print("|---|" + "---|" * (len(shown) + 1))
    for name, r in runs.items():
        cyc = r["cycles"]
        worst = [max(abs(p), abs(v)) for p, v in cyc]
        cells = [f"{cyc[c - 1][0]:+.2f}/{cyc[c - 1][1]:+.2f}" for c in shown]
        s = settled(worst)
        print(f"| {name} | " + " | ".join(cells) + f" | {s if s else 'never'} |")
    edges = [1, 11, 21, 101, 1001, 5001, 9001, n + 1]
    blocks = [(lo, min(hi - 1, n)) for lo, hi in zip(edges, edges[1:], strict=False) if lo <= n]
    print()
    print("mean peak / valley error [%] (and the worse one's largest |error|) per block of cycles")
    print("| PVC | " + " | ".join(f"c{lo}-{hi}" for lo, hi in blocks) + " |")
    print("|---|" + "---|" * len(blocks))
    for name, r in runs.items():
        cells = []
        for lo, hi in blocks:
            part = r["cycles"][lo - 1 : hi]
            pk, vl = [p for p, _ in part], [v for _, v in part]
            w = max(max(abs(p), abs(v)) for p, v in part)
            cells.append(f"{statistics.mean(pk):+.2f}/{statistics.mean(vl):+.2f} ({w:.3f})")
        print(f"| {name} | " + " | ".join(cells) + " |")
    stop = runs["on"]["stop"] if "on" in runs else None
    if stop is not None:
        print(f"\nthe drift event stopped the test at t = {stop['t_s']:.3f} s (the sine from "
              f"{runs['on']['t_sine']:.3f} s): {stop['reason']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
