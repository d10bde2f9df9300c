"""Force commissioning: the specimen identified from an excitation, a force law tuned on the identified model,
and what the tuned gains do against the shipped ones.

    python benchmarks/bench_force_commissioning.py [--json PATH] [--seeds 1,2,3] [--evaluations 40]

1. Identification: the default multisine excitation at 1 mm (1 kN on the 1e6 N/m specimen, clear of its
   2.8 kN failure) on the specimen scenario's true plant, one recording per seed; `identify` on each: the
   specimen's stiffness, damping and softening against the scenario's, with their 95% intervals.
2. Tuning: `hild tune --controller eso-force` and `--controller pid-force` with their defaults on the first
   seed's model file (in process, --no-check): wall and CPU time.
3. The force error of the shipped gains (configs/gains/tuned.toml) and of the tuned ones on the 1 Hz and the
   10 Hz force sines of the scenario (0.5-1.5 kN), mean |e| in N over noise seeds 1-3, full 10 s runs: on the
   identified model (its plant and specimen, the tuning's) and on the scenario's true plant and specimen
   (softening, damage, model mismatch the identification did not remove).
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser, quiet_cli, write_json  # noqa: E402
from hild.commission.config import config_from_dict  # noqa: E402
from hild.commission.experiment import safe_controller, simulate_excitation  # noqa: E402
from hild.commission.identify import identify  # noqa: E402
from hild.commission.model import load_model, model_toml  # noqa: E402
from hild.commission.tune_check import tuning_scenario  # noqa: E402
from hild.model import controllers  # noqa: E402
from hild.model.gains import load_gains  # noqa: E402
from hild.model.report import table  # noqa: E402
from hild.model.scenario import load_scenario  # noqa: E402
from hild.model.simulate import force_loop  # noqa: E402

AMPLITUDE = 0.001
LAWS = ("eso-force", "pid-force")
REFERENCES = ("sine1hz", "sine10hz")


def section_identify(seeds: tuple[int, ...], out: Path) -> tuple[list[dict[str, Any]], Path]:
    sc = load_scenario("specimen")
    assert sc.specimen is not None
    truth = {"specimen_k": sc.specimen.k, "specimen_c": sc.specimen.c, "specimen_softening": sc.specimen.a}
    rows = []
    first = out / "model.toml"
    for seed in seeds:
        ctrl = safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate)
        profile = config_from_dict({"excite": {"amplitude": AMPLITUDE}}).profile()
        rec = simulate_excitation(sc, profile, ctrl, seed=seed)
        t0 = time.perf_counter()
        ident = identify(rec, sc.nominal)
        wall = time.perf_counter() - t0
        assert ident.specimen is not None
        if seed == seeds[0]:
            first.write_text(model_toml(ident, f"bench seed {seed}"))
        for name, tv in truth.items():
            e = ident.specimen.estimates[name]
            rows.append(
                {
                    "seed": seed,
                    "name": name,
                    "truth": tv,
                    "value": e.value,
                    "low": e.low,
                    "high": e.high,
                    "error_pct": 100.0 * (e.value / tv - 1.0),
                    "pm_pct": 100.0 * e.rel_halfwidth,
                    "inside": e.contains(tv),
                    "resolved": ident.specimen.resolved(name) if name != "specimen_k" else True,
                    "identify_wall_s": wall,
                }
            )
    return rows, first


def section_tune(model: Path, out: Path, evaluations: int | None) -> tuple[dict[str, Any], Path]:
    gains = out / "tuned.toml"
    src = "tuned"
    res: dict[str, Any] = {}
    for law in LAWS:
        js = out / f"{law}.json"
        args = ["tune", "--controller", law, "--model", str(model), "--gains", src, "--out", str(gains)]
        args += ["--no-check", "--quiet", "--json", str(js)]
        if evaluations is not None:
            args += ["--evaluations", str(evaluations)]
        c0, t0 = time.process_time(), time.perf_counter()
        quiet_cli(args)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        summary = json.loads(js.read_text())["tuning"][law]
        res[law] = {
            "wall_s": wall,
            "cpu_s": cpu,
            "optimiser_wall_s": summary["wall_s"],
            "start_cost": summary["start_cost"],
            "cost": summary["cost"],
            "evaluations": summary["evaluations"],
        }
        src = str(gains)  # the second law's tuning keeps the first's gains in the same file
    return res, gains


def section_compare(model_path: Path, tuned_path: Path) -> list[dict[str, Any]]:
    sc = load_scenario("specimen")
    model = load_model(model_path)
    plants = {"identified model": tuning_scenario(sc, model), "true scenario": sc}
    shipped, tuned = load_gains("tuned"), load_gains(str(tuned_path))
    rows = []
    for law in LAWS:
        for where, psc in plants.items():
            for ref in REFERENCES:
                row: dict[str, Any] = {"law": law, "plant": where, "reference": ref}
                for tag, gs, nominal in (
                    ("shipped", shipped, sc.nominal),
                    ("tuned", tuned, model.nominal),
                ):
                    mus = []
                    for seed in (1, 2, 3):
                        c = controllers.make(law, gs.for_controller(law), nominal, 1.0 / psc.rate)
                        mus.append(force_loop(psc, ref, c, seed=seed).metrics.mu_N)  # type: ignore[arg-type]
                    row[f"{tag}_mu_N"] = statistics.fmean(mus)
                row["ratio"] = row["tuned_mu_N"] / row["shipped_mu_N"]
                rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__)
    p.add_argument("--seeds", default="1,2,3", help="excitation seeds (default 1,2,3)")
    p.add_argument("--evaluations", type=int, default=None, help="tuning evaluations (default: hild tune's)")
    args = p.parse_args(argv)
    seeds = tuple(int(s) for s in args.seeds.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        ident_rows, model = section_identify(seeds, out)
        print(
            table(
                ident_rows,
                (
                    ("seed", "seed", "{}"),
                    ("name", "estimate", "{}"),
                    ("truth", "true", "{:.5g}"),
                    ("value", "identified", "{:.5g}"),
                    ("low", "95% low", "{:.5g}"),
                    ("high", "95% high", "{:.5g}"),
                    ("error_pct", "error %", "{:+.2f}"),
                    ("pm_pct", "+-%", "{:.2f}"),
                    ("inside", "in CI", "{}"),
                    ("resolved", "in model", "{}"),
                ),
            )
        )
        tune, tuned = section_tune(model, out, args.evaluations)
        for law, r in tune.items():
            print(
                f"{law}: cost {r['start_cost']:.2f} -> {r['cost']:.2f}, {r['evaluations']} evaluations, "
                f"hild tune {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU (optimiser {r['optimiser_wall_s']:.1f} s)"
            )
        compare = section_compare(model, tuned)
        print(
            table(
                compare,
                (
                    ("law", "law", "{}"),
                    ("plant", "run on", "{}"),
                    ("reference", "force reference", "{}"),
                    ("shipped_mu_N", "shipped mu N", "{:.2f}"),
                    ("tuned_mu_N", "tuned mu N", "{:.2f}"),
                    ("ratio", "tuned/shipped", "{:.3f}"),
                ),
            )
        )
        tuned_text = tuned.read_text()
    if args.json is not None:
        write_json(args.json, {"identify": ident_rows, "tune": tune, "compare": compare, "gains": tuned_text})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
