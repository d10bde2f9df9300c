"""Commissioning a plant nothing was tuned for, end to end: excite, identify, tune, run the 0.1-5 Hz chirp.

    python benchmarks/bench_commission_unseen.py [--controllers eso-bsmc,pid] [--seeds 3] [--record-seed 1]
        [--json PATH]

The plant is benchmarks/scenarios/unseen.toml (its own truth: m x1.5, flow gain x1.6, beta_e x0.7, B x1.5,
K x0.8, C_t x1.5, a 3 ms valve lag, the realistic scenario's noise and load). The default excitation (multisine
5 mm, 0.2-20 Hz, 20 s) is played on it closed loop by the half-gain PID, recorded, and identified with
``hild identify --nominal realistic``; ``hild tune --model`` tunes each law with its defaults from the shipped
gains (configs/gains/tuned.toml). Then, on the true plant, the scenario's chirp (5 mm, 0.1 -> 5 Hz over 10 s)
and its sine, square and multisine, mean |e| [mm] over ``--seeds`` seeds, for: the shipped gains on the
realistic nominal model, the shipped gains on the identified model, and the tuned gains on the identified
model. Done when the last is not worse than the middle one on the chirp.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser, quiet_cli, write_json  # noqa: E402
from hild.commission.config import config_from_dict  # noqa: E402
from hild.commission.experiment import safe_controller, simulate_excitation  # noqa: E402
from hild.commission.model import load_model  # noqa: E402
from hild.model import controllers  # noqa: E402
from hild.model.gains import load_gains  # noqa: E402
from hild.model.scenario import load_scenario  # noqa: E402
from hild.model.simulate import classify_unstable, closed_loop  # noqa: E402

SCENARIO = ROOT / "benchmarks" / "scenarios" / "unseen.toml"
EVAL = ("chirp", "sine", "square", "multisine")


def run(sc: Any, name: str, gains: Any, nominal: Any, traj: str, seeds: int) -> tuple[float, int]:
    """Mean |e| [mm] over seeds on the true plant, and how many runs were unstable."""
    mus, bad = [], 0
    for seed in range(1, seeds + 1):
        c = controllers.make(name, gains, nominal, 1.0 / sc.rate)
        m = closed_loop(sc, traj, c, seed=seed).metrics
        mus.append(m.mu_mm)
        arrays = {k: np.array([getattr(m, k)]) for k in ("mu_mm", "max_ss_mm", "hf_mm")}
        bad += int(classify_unstable(arrays, sc.trajectory_named(traj).peak)[0])
    return statistics.fmean(mus), bad


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--controllers", default="eso-bsmc,pid")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--record-seed", type=int, default=1)
    args = ap.parse_args(argv)
    sc = load_scenario(str(SCENARIO))
    realistic = load_scenario("realistic")
    shipped = load_gains("tuned")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        ctrl = safe_controller("pid", "tuned", 0.5, realistic.nominal, sc.rate)
        rec = simulate_excitation(sc, config_from_dict({}).profile(), ctrl, seed=args.record_seed)
        rec.write(work / "rec.csv")
        model_path = work / "m.toml"
        quiet_cli(["identify", str(work / "rec.csv"), "--nominal", "realistic", "--out", str(model_path), "--quiet"])
        model = load_model(work / "m.toml")
        for name in args.controllers.split(","):
            out = work / f"{name}.toml"
            quiet_cli(
                ["tune", "--scenario", str(SCENARIO), "--model", str(work / "m.toml"), "--controller", name,
                 "--no-check", "--out", str(out), "--quiet"]
            )
            tuned = load_gains(str(out)).for_controller(name)
            variants = (
                ("shipped / nominal", shipped.for_controller(name), realistic.nominal),
                ("shipped / identified", shipped.for_controller(name), model.nominal),
                ("tuned / identified", tuned, model.nominal),
            )
            for label, g, nominal in variants:
                row: dict[str, Any] = {"controller": name, "variant": label}
                for traj in EVAL:
                    row[traj], row[traj + "_unstable"] = run(sc, name, g, nominal, traj, args.seeds)
                rows.append(row)
                print(
                    f"{name:<10} {label:<22} "
                    + "  ".join(f"{t} {row[t]:.4f}{'!' * row[t + '_unstable']}" for t in EVAL),
                    flush=True,
                )
    print("\nmean |e| mm on the true plant of unseen, 10 s, mean of seeds; ! = an unstable run")
    for name in args.controllers.split(","):
        a = next(r for r in rows if r["controller"] == name and r["variant"] == "shipped / identified")
        b = next(r for r in rows if r["controller"] == name and r["variant"] == "tuned / identified")
        verdict = "not worse" if b["chirp"] <= a["chirp"] else "WORSE"
        print(f"{name}: chirp tuned {b['chirp']:.4f} vs shipped {a['chirp']:.4f} on the identified model: {verdict}")
    if args.json is not None:
        write_json(args.json, {"rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
