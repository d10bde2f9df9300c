"""Speed of the control laws and of the offline simulation, measured side by side in one run.

    python benchmarks/bench_core.py [--json PATH] [--plants 256] [--repeat 5]

Reports, for each controller:
  * one ``step`` on plain floats: median and p99 [us] over single timed calls, and the same law on numpy
    arrays of one element (what using numpy for per-sample maths would cost), as a ratio;
  * a 10 s closed-loop run at 1 kHz on the realistic scenario (scalar path): median wall time [s];
  * the Monte Carlo: N plants x 10 s vectorised: plant-runs per second, and the ratio to the scalar loop's
    plant-runs per second measured in the same run.
and, for each force law, one ``step`` on plain floats with its ratio to ESO-BSMC's step measured in the same run,
and a 10 s force run at 1 kHz on the specimen scenario (its 1 Hz force sine, 1 kN +- 0.5 kN).
A fixed pure-Python float workload is timed first as the machine's yardstick: on a noisy shared machine, compare
ratios, not absolute times.
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.harness import parser, quantile, time_calls, write_json
from hild.model import controllers
from hild.model.force_reference import ForceSine
from hild.model.gains import load_gains
from hild.model.ops import ARRAY
from hild.model.scenario import load_scenario
from hild.model.simulate import batch, build_controller, closed_loop, force_loop, spread_plants


def timed_us(fn: Callable[[], object], n: int) -> list[float]:
    """``n`` calls of ``fn``, each timed [µs] (the harness's timer, nothing subtracted, as before)."""
    out: list[int] = []
    time_calls(fn, n, out)
    return [ns / 1e3 for ns in out]


def yardstick() -> float:
    """Median time [us] of a fixed ~40-flop float expression: the machine's speed today."""
    a, b, c = 1.1, 2.2, 3.3

    def work() -> float:
        x = a * b + c
        y = (x * x - a) / (b + 1.0) + math.sqrt(c * c + 1.0)
        return (x * y - a * c) / (1.0 + y * y) + (a - b) * (c - x) * 0.5 + y / (x + 1.0) - c * 0.25

    return statistics.median(timed_us(work, 20000))


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--plants", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args(argv)
    sc = load_scenario("realistic")
    gains = load_gains("tuned")
    ts = 1.0 / sc.rate
    result: dict = {"yardstick_us": yardstick(), "controllers": {}}
    rng = np.random.default_rng(0)
    for name in controllers.NAMES:
        g = gains.for_controller(name)
        c = controllers.make(name, g, sc.nominal, ts)
        ys = (0.01 * rng.standard_normal(64)).tolist()
        pls = (1e6 * rng.standard_normal(64)).tolist()
        i = [0]

        def step_float(c=c, ys=ys, pls=pls, i=i) -> None:
            k = i[0] = (i[0] + 1) & 63
            c.step(ys[k], pls[k], 0.005, 0.03, 0.1, 1.0)

        cv = controllers.make(name, g, sc.nominal, ts, ARRAY)
        cv.reset(np.zeros(1), np.zeros(1))
        ya, pa = np.array([0.001]), np.array([1e5])

        def step_array(cv=cv, ya=ya, pa=pa) -> None:
            cv.step(ya, pa, 0.005, 0.03, 0.1, 1.0)

        fl = timed_us(step_float, 50000)
        ar = timed_us(step_array, 5000)
        walls = []
        for r in range(args.repeat):
            ctrl = build_controller(name, gains, sc, sc.rate)
            t0 = time.perf_counter()
            closed_loop(sc, "sine", ctrl, seed=r + 1, duration=args.duration)
            walls.append(time.perf_counter() - t0)
        plants = spread_plants(sc, args.plants)
        t0 = time.perf_counter()
        batch(
            sc, "sine", build_controller(name, gains, sc, sc.rate, vector=True), plants, seed=1, duration=args.duration
        )
        mc_wall = time.perf_counter() - t0
        scalar_rps = 1.0 / statistics.median(walls)
        mc_rps = args.plants / mc_wall
        result["controllers"][name] = {
            "step_float_median_us": statistics.median(fl),
            "step_float_p99_us": quantile(sorted(fl), 0.99),
            "step_numpy1_median_us": statistics.median(ar),
            "numpy1_over_float": statistics.median(ar) / statistics.median(fl),
            "closed_loop_10s_median_s": statistics.median(walls),
            "closed_loop_10s_max_s": max(walls),
            "mc_plants": args.plants,
            "mc_wall_s": mc_wall,
            "mc_plant_runs_per_s": mc_rps,
            "scalar_plant_runs_per_s": scalar_rps,
            "mc_over_scalar": mc_rps / scalar_rps,
        }
    result["force_controllers"] = _force_laws(args, gains, rng, result["controllers"].get("eso-bsmc"))
    print(f"yardstick (fixed float expression): {result['yardstick_us']:.3f} us")
    hdr = (
        f"{'controller':<13} {'step us p50':>11} {'p99':>7} {'numpy1/float':>12} {'10 s run s':>10} "
        f"{'max':>6} {'MC runs/s':>9} {'MC/scalar':>9}"
    )
    print(hdr)
    print("-" * len(hdr))
    for name, r in result["controllers"].items():
        print(
            f"{name:<13} {r['step_float_median_us']:>11.2f} {r['step_float_p99_us']:>7.2f} "
            f"{r['numpy1_over_float']:>11.1f}x {r['closed_loop_10s_median_s']:>10.3f} "
            f"{r['closed_loop_10s_max_s']:>6.3f} {r['mc_plant_runs_per_s']:>9.1f} {r['mc_over_scalar']:>8.1f}x"
        )
    print(f"\n{'force law':<13} {'step us p50':>11} {'p99':>7} {'/eso-bsmc':>9} {'10 s run s':>10}")
    for name, r in result["force_controllers"].items():
        print(
            f"{name:<13} {r['step_float_median_us']:>11.2f} {r['step_float_p99_us']:>7.2f} "
            f"{r['over_eso_bsmc']:>8.2f}x {r['force_loop_10s_median_s']:>10.3f}"
        )
    if args.json:
        write_json(args.json, result)
    return 0


def _force_laws(args: object, gains: object, rng: np.random.Generator, eso: dict | None) -> dict:
    """The force laws' step on floats (against ESO-BSMC's of the same run) and a 10 s force run each."""
    sc = load_scenario("specimen")
    ts = 1.0 / sc.rate
    out = {}
    for name in controllers.FORCE_NAMES:
        c = controllers.make(name, gains.for_controller(name), sc.nominal, ts)  # type: ignore[attr-defined]
        fs = (1000.0 + 100.0 * rng.standard_normal(64)).tolist()
        pls = (3e6 + 1e5 * rng.standard_normal(64)).tolist()
        i = [0]

        def step_float(c=c, fs=fs, pls=pls, i=i) -> None:
            k = i[0] = (i[0] + 1) & 63
            c.step(0.001, pls[k], fs[k], 1000.0, 3000.0, 1e4, 1e5)

        fl = timed_us(step_float, 50000)
        walls = []
        for r in range(args.repeat):  # type: ignore[attr-defined]
            law = build_controller(name, gains, sc, sc.rate)  # type: ignore[arg-type]
            t0 = time.perf_counter()
            force_loop(sc, ForceSine(1000.0, 500.0, 1.0), law, seed=r + 1, duration=args.duration)  # type: ignore[arg-type, attr-defined]
            walls.append(time.perf_counter() - t0)
        med = statistics.median(fl)
        out[name] = {
            "step_float_median_us": med,
            "step_float_p99_us": quantile(sorted(fl), 0.99),
            "over_eso_bsmc": med / eso["step_float_median_us"] if eso else math.nan,
            "force_loop_10s_median_s": statistics.median(walls),
        }
    return out


if __name__ == "__main__":
    sys.exit(main())
