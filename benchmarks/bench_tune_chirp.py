"""What tuning does to tracking outside its cost: the mean |e| on the 0.1-5 Hz chirp of the shipped gains and of
the gains ``hild tune`` makes, per law, on the realistic scenario.

    python benchmarks/bench_tune_chirp.py [--controllers eso-bsmc,pid,backstepping] [--trajectories sine,square]
        [--seeds 3] [--json PATH]

Each law is tuned from the shipped gains (configs/gains/tuned.toml) with the tuner's defaults (48 plants x 5 s,
40 evaluations, 2 samples of delay margin) on the realistic scenario's nominal model, with the cost's
trajectories ``--trajectories`` (default: the tuner's own default). Both gain sets then run the scenario's
chirp (5 mm, 0.1 -> 5 Hz over 10 s), sine, square and multisine on the true plant, 10 s, mean of ``--seeds``
seeds; the table gives mean |e| [mm] and the tuned/shipped ratio. Also the tuning wall time.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser, write_json  # noqa: E402
from hild.commission.tune import Tuner, TuneSpec, get_gain  # noqa: E402
from hild.commission.tune_check import monte_carlo_plants  # noqa: E402
from hild.model import controllers  # noqa: E402
from hild.model.gains import load_gains  # noqa: E402
from hild.model.scenario import load_scenario  # noqa: E402
from hild.model.simulate import closed_loop  # noqa: E402

EVAL = ("chirp", "sine", "square", "multisine")


def mu(sc: Any, name: str, gains: Any, traj: str, seeds: int) -> float:
    runs = []
    for seed in range(1, seeds + 1):
        c = controllers.make(name, gains, sc.nominal, 1.0 / sc.rate)
        runs.append(closed_loop(sc, traj, c, seed=seed).metrics.mu_mm)
    return statistics.fmean(runs)


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--controllers", default="eso-bsmc,pid,backstepping")
    ap.add_argument("--trajectories", default=None, help="the cost's trajectories (default: the tuner's)")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args(argv)
    sc = load_scenario("realistic")
    rows = []
    for name in args.controllers.split(","):
        shipped = load_gains("tuned").for_controller(name)
        spec = TuneSpec(name) if args.trajectories is None else TuneSpec(name, tuple(args.trajectories.split(",")))
        plants = monte_carlo_plants(sc, None, spec.plants, sc.monte_carlo.spread, spec.seed)
        t0 = time.perf_counter()
        tuner = Tuner(sc, shipped, spec, plants)
        best = tuner.run()
        wall = time.perf_counter() - t0
        gains = ", ".join(f"{p.name} {get_gain(shipped, p):.4g}->{get_gain(best.gains, p):.4g}" for p in tuner.space)
        row: dict[str, Any] = {"controller": name, "cost": ",".join(spec.trajectories), "wall_s": wall, "gains": gains}
        for traj in EVAL:
            a, b = mu(sc, name, shipped, traj, args.seeds), mu(sc, name, best.gains, traj, args.seeds)
            row[traj] = {"shipped": a, "tuned": b, "ratio": b / a}
        rows.append(row)
        print(
            f"{name:<13} cost {row['cost']:<18} tune {wall:6.1f} s  "
            + "  ".join(f"{t} {row[t]['shipped']:.4f}->{row[t]['tuned']:.4f} (x{row[t]['ratio']:.2f})" for t in EVAL)
            + f"  [{gains}]",
            flush=True,
        )
    if args.json is not None:
        write_json(args.json, {"rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
