"""Cost of one plant step (RK4, one substep of 1 ms, valve lag on) without and with a specimen, in one run.

    python -m benchmarks.bench_plant [--rounds 20] [--calls 2000] [--json PATH]   # from the repository root

Variants, interleaved round by round, each call timed on its own minus the empty timer's median: ``plant`` (the
realistic scenario's true plant, no specimen), ``specimen/linear`` (a 1e6 N/m spring and damper), ``specimen``
(the shipped specimen scenario's: softening, damage, failure checked every step). The command is a 3 Hz sine
that makes the specimen reverse (its cycle counting and damage included). Compare the ratios, not the times.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable

from benchmarks.harness import add_ratios, cost_stats, interleave, parser, time_calls, timer_overhead_ns, write_json
from hild.model.plant import Plant
from hild.model.scenario import load_scenario
from hild.model.specimen import SpecimenParams


def _stepper(plant: Plant, calls: int) -> Callable[[list[int]], None]:
    plant.reset()
    commands = [2.0 * math.sin(2 * math.pi * 3.0 * k * 1e-3) for k in range(1000)]
    i = [0]
    step = plant.step

    def one() -> None:
        k = i[0] = (i[0] + 1) % 1000
        step(commands[k], 0.0, 1e-3, 1)

    return lambda out: time_calls(one, calls, out)


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args(argv)
    truth = load_scenario("realistic").truth
    shipped = load_scenario("specimen")
    variants = {
        "plant": _stepper(Plant(truth), args.calls),
        "specimen/linear": _stepper(Plant(truth, specimen=SpecimenParams(k=1e6, c=200.0)), args.calls),
        "specimen": _stepper(Plant(shipped.truth, specimen=shipped.specimen), args.calls),
    }
    overhead = timer_overhead_ns()
    samples = interleave(variants, args.rounds)
    stats = {name: cost_stats(s, overhead) for name, s in samples.items()}
    add_ratios(stats, "plant", "median_us", "over_plant")
    print(f"timer overhead subtracted: {overhead:.0f} ns per call")
    print(f"{'variant':<18} {'median µs':>10} {'p99 µs':>8} {'/ plant':>8}")
    for name, s in stats.items():
        print(f"{name:<18} {s['median_us']:>10.2f} {s['p99_us']:>8.2f} {s['over_plant']:>7.2f}x")
    if args.json is not None:
        write_json(args.json, {"variants": stats})
    return 0


if __name__ == "__main__":
    sys.exit(main())
