"""How long ``hild tune`` takes to tune one law with its defaults (48 plants x 5 s, 40 evaluations, 2 samples of
delay margin, the realistic scenario's nominal model), against references measured in the same run.

    python benchmarks/bench_tune_speed.py [--controller eso-bsmc] [--reference TREE] [--rounds 1] [--json PATH]

References: one 48-plant x 5 s Monte Carlo batch of the sine (what a cost evaluation of one trajectory cost
before the tuner ran its candidates side by side), and with ``--reference TREE`` the same tuning by another
source tree of hild (e.g. ``git archive`` of an earlier commit unpacked), each tuning in a child process of its
own, in an order rotated every round so drift of the machine falls on both alike. Each tree tunes with its own
defaults (its cost's trajectories, its search) and its own configs/ (``HILD_CONFIG_DIR``).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser, rotated, write_json  # noqa: E402

CHILD = """
import json, sys, time
from hild.commission.tune import Tuner, TuneSpec
from hild.commission.tune_check import monte_carlo_plants
from hild.model.gains import load_gains
from hild.model.scenario import load_scenario
from hild.model.simulate import batch, build_controller
name = sys.argv[1]
sc = load_scenario("realistic")
spec = TuneSpec(name)
plants = monte_carlo_plants(sc, None, spec.plants, sc.monte_carlo.spread, spec.seed)
ctrl = build_controller(name, load_gains("tuned"), sc, sc.rate, vector=True)
t0 = time.perf_counter()
batch(sc, "sine", ctrl, plants, seed=spec.seed, duration=spec.duration)
t_batch = time.perf_counter() - t0
t0 = time.perf_counter()
tuner = Tuner(sc, load_gains("tuned").for_controller(name), spec, plants)
best = tuner.run()
wall = time.perf_counter() - t0
print(json.dumps({"tune_s": wall, "batch_s": t_batch, "evaluations": len(tuner.history),
                  "trajectories": list(spec.trajectories), "start_cost": tuner.start_eval.cost, "cost": best.cost}))
"""


def child(tree: Path, name: str) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(tree), HILD_CONFIG_DIR=str(tree / "configs"))  # each tree its configs
    out = subprocess.run(
        [sys.executable, "-c", CHILD, name], env=env, cwd=tree, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--controller", default="eso-bsmc")
    ap.add_argument("--reference", type=Path, default=None, help="another hild source tree to time alike")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args(argv)
    trees = {"this": ROOT} if args.reference is None else {"this": ROOT, "reference": args.reference.resolve()}
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in trees}
    t0 = time.perf_counter()
    for r in range(args.rounds):
        for label in rotated(list(trees), r):
            res = child(trees[label], args.controller)
            runs[label].append(res)
            print(
                f"round {r + 1} {label:<9} tune {res['tune_s']:6.1f} s ({res['evaluations']} evaluations, cost "
                f"{'+'.join(res['trajectories'])}: {res['start_cost']:.3f} -> {res['cost']:.3f}); one 48 x 5 s "
                f"batch {res['batch_s']:.2f} s; tune = {res['tune_s'] / res['batch_s']:.1f} batches",
                flush=True,
            )
    summary: dict[str, Any] = {}
    for label, rs in runs.items():
        summary[label] = {
            "tune_s": statistics.median(x["tune_s"] for x in rs),
            "batch_s": statistics.median(x["batch_s"] for x in rs),
        }
    if "reference" in summary:
        ratio = summary["reference"]["tune_s"] / summary["this"]["tune_s"]
        summary["speedup"] = ratio
        print(
            f"{args.controller}: reference {summary['reference']['tune_s']:.1f} s, "
            f"this {summary['this']['tune_s']:.1f} s (medians of {args.rounds}): x{ratio:.1f} faster; "
            f"total {time.perf_counter() - t0:.0f} s"
        )
    if args.json is not None:
        write_json(args.json, {"runs": runs, "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
