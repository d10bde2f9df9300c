"""Commissioning: how long `hild identify` and `hild tune` take, how well identification recovers known
plants, and what the tuned gains do against the hand-tuned ones on plants those were not made for.

    python benchmarks/bench_commissioning.py [--json PATH] [--quick] [--seeds 3] [--repeat 3]
        [--sections 0,1,2,3]

0. What the excitation costs the loop: one eval(t) of the default profile, as a ratio to a sine's.

1. Identification of the realistic scenario's true plant from a 20 s excitation recording (the scenario's
   noise): true vs identified with 95% intervals; `hild identify` wall time (median of --repeat runs,
   in-process CLI with file read and model write) as a ratio to the simulation of the 20 s recording itself,
   measured in the same run. The three methods (ee, oe, combined) over --seeds recordings: mean |error| per
   parameter, interval coverage, fit on the simulated response, wall time. 2. `hild tune --controller
   eso-bsmc` on that identified model: wall time of the optimisation and of the final check, as ratios to one
   cost evaluation's worth of Monte Carlo (a 48-plant x 5 s batch), measured in the run. 3. On two plants that
   differ from the nominal one (benchmarks/scenarios/flow2.toml: flow gain x2, beta06.toml: beta_e x0.6):
   excite, identify, tune ESO-BSMC, and compare the hand-tuned gains (configs/gains/tuned.toml) on the nominal
   and on the identified model with the tuned gains: mu, max error, chatter on the true plant; Monte Carlo p95
   of mu and unstable counts (nominal delay and +2 samples). --quick: 12 tuning evaluations and a 32-plant
   check instead of 40 and 128.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser, quiet_cli, timed, write_json  # noqa: E402
from hild.commission.config import config_from_dict  # noqa: E402
from hild.commission.estimate import lumped_of  # noqa: E402
from hild.commission.experiment import safe_controller, simulate_excitation  # noqa: E402
from hild.commission.identify import METHODS, IdentifyOptions, identify  # noqa: E402
from hild.commission.tune_check import COLUMNS as CHECK_COLUMNS  # noqa: E402
from hild.commission.tune_check import monte_carlo_plants  # noqa: E402
from hild.model.gains import load_gains  # noqa: E402
from hild.model.report import table  # noqa: E402
from hild.model.scenario import Scenario, load_scenario  # noqa: E402
from hild.model.simulate import batch, build_controller  # noqa: E402
from hild.model.trajectories import Sine  # noqa: E402

SCENARIOS = ROOT / "benchmarks" / "scenarios"
PARAMS = ("m", "B", "K", "flow_gain", "beta_over_vt", "C_t", "valve_tau")


def scenario(name: str) -> tuple[Scenario, str]:
    path = SCENARIOS / f"{name}.toml"
    arg = str(path) if path.is_file() else name
    return load_scenario(arg), arg


def record(sc: Scenario, seed: int) -> Any:
    ctrl = safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate)
    return simulate_excitation(sc, config_from_dict({}).profile(), ctrl, seed=seed)


def section_profile() -> dict[str, float]:
    """What the excitation costs the loop per cycle: eval(t) of the default profile against a sine's."""
    profile = config_from_dict({}).profile()
    sine = Sine()
    out = {}
    for name, fn in (("profile", profile.eval), ("sine", sine.eval)):
        ns = []
        clock = time.perf_counter_ns
        for k in range(20000):
            t0 = clock()
            fn(k * 1e-3)
            ns.append(clock() - t0)
        ns.sort()
        out[name + "_p50_us"] = ns[len(ns) // 2] / 1e3
        out[name + "_p99_us"] = ns[int(0.99 * len(ns))] / 1e3
    print("\n== 0. the excitation in the loop: one eval(t) of the default profile (34-line multisine)")
    print(
        f"profile p50 {out['profile_p50_us']:.2f} us, p99 {out['profile_p99_us']:.2f} us; sine p50 "
        f"{out['sine_p50_us']:.2f} us; ratio {out['profile_p50_us'] / out['sine_p50_us']:.0f}x"
    )
    return out


def section_identify(work: Path, repeat: int, seeds: int) -> dict[str, Any]:
    sc, _ = scenario("realistic")
    t_sim, rec = timed(lambda: record(sc, 1), repeat)
    rec_path = work / "realistic.csv"
    rec.write(rec_path)
    js = work / "ident.json"
    args = [
        "identify",
        str(rec_path),
        "--truth",
        "realistic",
        "--out",
        str(work / "realistic-model.toml"),
        "--json",
        str(js),
        "--quiet",
    ]
    t_id, _ = timed(lambda: quiet_cli(args), repeat)
    rows = json.loads(js.read_text())["rows"]
    print("\n== 1. identification of the realistic true plant, 20 s excitation, the scenario's noise (seed 1)")
    cols = (
        ("name", "parameter", "{}"),
        ("truth", "true", "{:.5g}"),
        ("value", "identified", "{:.5g}"),
        ("low", "95% low", "{:.5g}"),
        ("high", "95% high", "{:.5g}"),
        ("error", "error %", "{:+.2f}"),
        ("inside", "in CI", "{}"),
    )
    print(table([r for r in rows if "truth" in r], cols))
    print(
        f"hild identify: {t_id:.2f} s (median of {repeat}); simulating the 20 s recording: {t_sim:.2f} s; "
        f"ratio {t_id / t_sim:.1f}x"
    )
    truth = lumped_of(sc.truth)
    per: dict[str, dict[str, list[float]]] = {m: {} for m in METHODS}
    cover: dict[str, dict[str, list[bool]]] = {m: {} for m in METHODS}
    fits: dict[str, list[tuple[float, float, float]]] = {m: [] for m in METHODS}
    for seed in range(1, seeds + 1):
        r = record(sc, seed)
        for method in METHODS:
            t0 = time.perf_counter()
            ident = identify(r, sc.nominal, IdentifyOptions(method=method))
            wall = time.perf_counter() - t0
            q = ident.fit[method]
            fits[method].append((q["nrmse_y"], q["nrmse_p_l"], wall))
            for k in PARAMS:
                e = ident.estimates[k]
                per[method].setdefault(k, []).append(abs(e.value / truth[k] - 1.0) * 100.0)
                cover[method].setdefault(k, []).append(e.contains(truth[k]))
    mrows = []
    for method in METHODS:
        row: dict[str, Any] = {"method": method}
        for k in PARAMS:
            row[k] = statistics.fmean(per[method][k])
        row["covered"] = f"{sum(sum(v) for v in cover[method].values())}/{len(PARAMS) * seeds}"
        f = np.array(fits[method])
        row["nrmse_y"], row["nrmse_p_l"], row["wall"] = f.mean(axis=0)
        mrows.append(row)
    print(
        f"\nmethods over {seeds} recordings: mean |error| % per parameter, truth inside the 95% interval, "
        f"fit on "
        f"the simulated response, wall time"
    )
    mcols = (
        ("method", "method", "{}"),
        *((k, k, "{:.2f}") for k in PARAMS),
        ("covered", "in CI", "{}"),
        ("nrmse_y", "nrmse y", "{:.4f}"),
        ("nrmse_p_l", "nrmse P_L", "{:.4f}"),
        ("wall", "wall s", "{:.1f}"),
    )
    print(table(mrows, mcols))
    return {"rows": rows, "identify_s": t_id, "simulate_s": t_sim, "methods": mrows}


def section_tune(work: Path, quick: bool) -> dict[str, Any]:
    sc, _ = scenario("realistic")
    evals, check_plants = (12, 32) if quick else (40, 128)
    plants = monte_carlo_plants(sc, None, 48, 0.3, 11)
    ctrl = build_controller("eso-bsmc", load_gains("tuned"), sc, sc.rate, vector=True)
    t0 = time.perf_counter()
    batch(sc, "sine", ctrl, plants, seed=11, duration=5.0)
    t_batch = time.perf_counter() - t0
    js = work / "tune.json"
    args = [
        "tune",
        "--model",
        str(work / "realistic-model.toml"),
        "--controller",
        "eso-bsmc",
        "--evaluations",
        str(evals),
        "--check-plants",
        str(check_plants),
        "--out",
        str(work / "realistic-gains.toml"),
        "--json",
        str(js),
        "--quiet",
    ]
    t0 = time.perf_counter()
    quiet_cli(args)
    t_all = time.perf_counter() - t0
    res = json.loads(js.read_text())
    t_opt = res["tuning"]["eso-bsmc"]["wall_s"]
    print(
        f"\n== 2. hild tune --controller eso-bsmc on the identified realistic model ({evals} evaluations "
        f"of 48 plants x 5 s, check {check_plants} plants x 10 s)"
    )
    print(
        f"optimisation {t_opt:.0f} s, check {t_all - t_opt:.0f} s, total {t_all:.0f} s; "
        f"one 48-plant x 5 s batch: {t_batch:.2f} s; optimisation = {t_opt / t_batch:.0f} batches, "
        f"total = {t_all / t_batch:.0f} batches"
    )
    print(table(res["check"], CHECK_COLUMNS))
    return {
        "optimise_s": t_opt,
        "total_s": t_all,
        "batch_s": t_batch,
        "evaluations": evals,
        "check": res["check"],
    }


def section_plants(work: Path, quick: bool) -> dict[str, Any]:
    evals, check_plants = (12, 32) if quick else (40, 128)
    out: dict[str, Any] = {}
    all_rows = []
    for name in ("flow2", "beta06"):
        sc, arg = scenario(name)
        rec = record(sc, 1)
        rec_path = work / f"{name}.csv"
        rec.write(rec_path)
        model = work / f"{name}-model.toml"
        quiet_cli(["identify", str(rec_path), "--out", str(model), "--quiet"])
        js = work / f"{name}-tune.json"
        quiet_cli(
            [
                "tune",
                "--scenario",
                arg,
                "--model",
                str(model),
                "--controller",
                "eso-bsmc",
                "--evaluations",
                str(evals),
                "--check-plants",
                str(check_plants),
                "--out",
                str(work / f"{name}-gains.toml"),
                "--json",
                str(js),
                "--quiet",
            ]
        )
        rows = json.loads(js.read_text())["check"]
        for r in rows:
            r["plant"] = name
        all_rows += rows
        out[name] = rows
    print(
        f"\n== 3. hand-tuned (configs/gains/tuned.toml) against tuned ESO-BSMC gains on plants that differ "
        f"from the "
        f"nominal one; mu/max/chatter on the true plant (3 seeds x 10 s), MC {check_plants} plants x 10 s"
    )
    cols = (
        ("plant", "plant", "{}"),
        ("variant", "gains / model", "{}"),
        ("trajectory", "trajectory", "{}"),
        ("mu_mm", "mu mm", "{:.4f}"),
        ("max_ss_mm", "max>=1s mm", "{:.3f}"),
        ("chatter", "chatter V", "{:.4f}"),
        ("mc_p95", "MC p95 mu", "{:.4f}"),
        ("mc_unstable", "unstable", "{}"),
        ("mc_unstable_delayed", "unstable +2", "{}"),
    )
    print(table(all_rows, cols))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sections", default="0,1,2,3", help="which sections to run (2 needs 1)")
    args = ap.parse_args(argv)
    sections = {int(x) for x in args.sections.split(",")}
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if 0 in sections:
            result["profile"] = section_profile()
        if 1 in sections or 2 in sections:
            result["identify"] = section_identify(work, args.repeat, args.seeds)
        if 2 in sections:
            result["tune"] = section_tune(work, args.quick)
        if 3 in sections:
            result["plants"] = section_plants(work, args.quick)
    if args.json is not None:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
