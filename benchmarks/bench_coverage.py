"""Coverage of the identified 95% intervals: over simulated excitation recordings with a known truth, how often
each parameter's interval contains it.

    python benchmarks/bench_coverage.py [--seeds 20] [--first 1] [--scenario realistic] [--method combined]
        [--json PATH]

Each seed records the default excitation (multisine 5 mm, 0.2-20 Hz, 20 s, a half-gain PID tracking it) on
the scenario's true plant with its noise, identifies it, and checks each identified lumped parameter against
the truth. A 95% interval should miss in about 1 seed of 20 (binomial: 4 or more misses of 20, p < 0.02, say
the interval is too narrow).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser, write_json  # noqa: E402
from hild.commission.config import config_from_dict  # noqa: E402
from hild.commission.estimate import lumped_of  # noqa: E402
from hild.commission.experiment import safe_controller, simulate_excitation  # noqa: E402
from hild.commission.identify import IdentifyOptions, identify  # noqa: E402
from hild.model.scenario import load_scenario  # noqa: E402

PARAMS = ("m", "B", "K", "flow_gain", "beta_over_vt", "C_t", "valve_tau")


def one(sc: Any, seed: int, method: str) -> dict[str, Any]:
    ctrl = safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate)
    rec = simulate_excitation(sc, config_from_dict({}).profile(), ctrl, seed=seed)
    ident = identify(rec, sc.nominal, IdentifyOptions(method=method))
    truth = lumped_of(sc.truth)
    row: dict[str, Any] = {"seed": seed}
    for k in PARAMS:
        e = ident.estimates[k]
        row[k] = {
            "inside": bool(e.contains(truth[k])),
            "error_pct": (e.value / truth[k] - 1.0) * 100.0,
            "rel_halfwidth_pct": e.rel_halfwidth * 100.0,
        }
    return row


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first", type=int, default=1)
    ap.add_argument("--scenario", default="realistic")
    ap.add_argument("--method", default="combined")
    args = ap.parse_args(argv)
    sc = load_scenario(args.scenario)
    rows = []
    t0 = time.perf_counter()
    for seed in range(args.first, args.first + args.seeds):
        rows.append(one(sc, seed, args.method))
        print(f"seed {seed}: " + " ".join(f"{k}{'' if rows[-1][k]['inside'] else '!'}" for k in PARAMS), flush=True)
    n = len(rows)
    last = args.first + n - 1
    print(f"\n{args.scenario}, {args.method}, seeds {args.first}..{last} ({time.perf_counter() - t0:.0f} s)")
    print(f"{'parameter':<14}{'covered':>10}{'rms error %':>14}{'mean half-width %':>20}")
    summary = {}
    for k in PARAMS:
        inside = sum(r[k]["inside"] for r in rows)
        rms = (sum(r[k]["error_pct"] ** 2 for r in rows) / n) ** 0.5
        hw = sum(r[k]["rel_halfwidth_pct"] for r in rows) / n
        summary[k] = {"covered": inside, "n": n, "rms_error_pct": rms, "mean_halfwidth_pct": hw}
        print(f"{k:<14}{f'{inside}/{n}':>10}{rms:>14.3f}{hw:>20.3f}")
    if args.json is not None:
        write_json(args.json, {"rows": rows, "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
