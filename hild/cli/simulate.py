"""``hild simulate``: offline closed-loop comparison of the controllers, and the Monte Carlo.

Position laws run on a scenario's position trajectories; on a scenario with a ``[specimen]`` and
``[force_trajectories]`` the force laws run on those force references too (``--mode``), their rows saying
``"mode": "force"`` and giving the errors in newtons (``mu_N``, ``max_N``, ...; a position row's are in mm).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hild import extras
from hild.cli.common import (
    MAX_DELAY,
    MAX_DURATION_S,
    MAX_PLANTS,
    MAX_RUN_STEPS,
    MAX_SEEDS,
    Progress,
    bounded_float,
    bounded_int,
    check_batch,
    check_output,
    check_run_steps,
    fraction,
    write_output,
)
from hild.errors import ConfigError
from hild.model.controllers import FORCE_NAMES, NAMES
from hild.model.gains import GainSet, load_gains
from hild.model.report import FORCE_COLUMNS, paper_note, plot, table
from hild.model.scenario import Scenario, load_nominal_file, load_scenario
from hild.model.simulate import (
    RunResult,
    batch,
    build_controller,
    closed_loop,
    force_loop,
    spread_plants,
    summarize_batch,
)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "simulate",
        help="offline closed-loop simulation: compare controllers, Monte Carlo over plants",
        description="Run scenarios x trajectories x controllers offline (no CAN, no real time) and print the "
        "tracking metrics; mean over seeds.",
    )
    p.add_argument(
        "--scenario",
        action="append",
        metavar="NAME|PATH",
        help="scenario name (shipped: paper, realistic) or TOML path; repeat for several (default: realistic)",
    )
    p.add_argument(
        "--trajectory",
        default=None,
        metavar="NAME|all",
        help="trajectory of the scenario, or 'all' (default: the scenario's own)",
    )
    p.add_argument(
        "--controller",
        default="all",
        choices=(*NAMES, *FORCE_NAMES, "all"),
        help="all: every law of the --mode the gain set has gains for (a force law: --mode force is implied)",
    )
    p.add_argument(
        "--mode",
        default=None,
        choices=("position", "force", "all"),
        help="position: the position laws on the position trajectories; force: the force laws on the scenario's "
        "[force_trajectories] (a scenario with a [specimen]); all: both, force only where a scenario has force "
        "trajectories (default: all, or the mode of --controller)",
    )
    p.add_argument(
        "--force-trajectory",
        default="all",
        metavar="NAME|all",
        help="force trajectory of the scenario, or 'all' (default: all of them)",
    )
    p.add_argument("--gains", default="tuned", metavar="tuned|paper|PATH", help="gain set (default: tuned)")
    p.add_argument(
        "--nominal",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="the controllers' nominal model from this file's [nominal] table (e.g. what hild identify wrote); "
        "the simulated plant stays each scenario's truth",
    )
    p.add_argument(
        "--seeds",
        type=bounded_int(1, MAX_SEEDS),
        default=None,
        metavar="N",
        help=f"number of noise seeds to average, at most {MAX_SEEDS} (default: the scenario's list)",
    )
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, MAX_DURATION_S, "s"),
        default=None,
        metavar="S",
        help=f"seconds per run, at most {MAX_DURATION_S:g} (and {MAX_RUN_STEPS:g} steps per run)",
    )
    p.add_argument(
        "--rate", type=bounded_float(10.0, 100_000.0, "Hz", lo_open=False), default=None, metavar="HZ",
        help="control rate, 10-100000",
    )  # fmt: skip
    p.add_argument(
        "--delay",
        type=bounded_int(0, MAX_DELAY),
        default=0,
        metavar="SAMPLES",
        help=f"extra loop delay in samples, at most {MAX_DELAY}",
    )
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the rows as JSON")
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="PATH.png",
        help="the paper's Fig. 2-5 in one figure, for the first scenario and trajectory",
    )
    p.add_argument(
        "--monte-carlo",
        type=bounded_int(1, MAX_PLANTS),
        default=None,
        metavar="N",
        help=f"also run N plants spread around the nominal model, vectorised (position laws); at most {MAX_PLANTS}",
    )
    p.add_argument(
        "--spread",
        type=fraction,
        default=None,
        metavar="REL",
        help="Monte Carlo spread, +-REL of nominal (default: the scenario's, 0.3)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _seeds(scenario: Scenario, n: int | None) -> list[int]:
    seeds = list(scenario.seeds)
    if n is None:
        return seeds
    while len(seeds) < n:
        seeds.append(max(seeds) + 1)
    return seeds[:n]


def _trajectories(scenario: Scenario, name: str | None) -> list[str]:
    if name is None:
        return [scenario.trajectory]
    if name == "all":
        return list(scenario.trajectories)
    scenario.trajectory_named(name)
    return [name]


def _modes(args: argparse.Namespace) -> tuple[bool, bool]:
    """(run position laws, run force laws) from --mode and --controller; ConfigError if they disagree."""
    if args.controller == "all":
        mode = args.mode or "all"
        return mode in ("position", "all"), mode in ("force", "all")
    own = "force" if args.controller in FORCE_NAMES else "position"
    if args.mode not in (None, own):
        raise ConfigError(f"--controller {args.controller} is a {own} law; --mode {args.mode} does not run it")
    return own == "position", own == "force"


def _force_trajectories(scenario: Scenario, name: str) -> list[str]:
    if name == "all":
        return list(scenario.force_trajectories)
    scenario.force_trajectory_named(name)
    return [name]


def run(args: argparse.Namespace) -> int:
    check_output("--json", args.json)
    check_output("--plot", args.plot, (".png",))
    if args.plot is not None:
        extras.require("--plot", "commission", ("matplotlib",))
    scenarios = [load_scenario(s) for s in (args.scenario or ["realistic"])]
    if args.nominal is not None:
        nominal = load_nominal_file(args.nominal)
        scenarios = [sc.with_overrides(nominal=nominal) for sc in scenarios]
    gains = load_gains(args.gains)
    position, force = _modes(args)
    ctrl_names = (gains.available() if args.controller == "all" else [args.controller]) if position else []
    force_names = (gains.available("force") if args.controller == "all" else [args.controller]) if force else []
    for cname in (*ctrl_names, *force_names):
        gains.for_controller(cname)  # refused now, not after the first runs, if the set has no gains for it
    explicit = args.controller != "all" or args.mode == "force"
    if force:
        for sc in scenarios:
            if explicit and not sc.force_trajectories:
                raise ConfigError(
                    f"scenario {sc.name!r} has no [force_trajectories]"
                    f"{'' if sc.specimen is not None else ' (nor a [specimen])'}: no force reference for the force laws"
                )
    plan = []
    force_plan = []
    for sc in scenarios:
        rate = args.rate or sc.rate
        duration = args.duration or sc.duration
        check_run_steps(duration, rate, f"scenario {sc.name}")
        if args.monte_carlo and ctrl_names:
            check_batch(args.monte_carlo, duration, rate, f"--monte-carlo, scenario {sc.name}")
        if ctrl_names:
            for tname in _trajectories(sc, args.trajectory):
                for cname in ctrl_names:
                    plan.append((sc, tname, cname, rate, _seeds(sc, args.seeds)))
        if force_names and sc.force_trajectories:
            for fname in _force_trajectories(sc, args.force_trajectory):
                for cname in force_names:
                    force_plan.append((sc, fname, cname, rate, _seeds(sc, args.seeds)))
    total = sum(len(p[4]) for p in (*plan, *force_plan))
    progress = Progress(total, "simulate", quiet=args.quiet)
    rows: list[dict[str, Any]] = []
    plotted: list[RunResult] = []
    for sc, tname, cname, rate, seeds in plan:
        results = []
        for i, seed in enumerate(seeds):
            ctrl = build_controller(cname, gains, sc, rate)
            record = args.plot is not None and i == 0 and sc is scenarios[0] and tname == plan[0][1]
            r = closed_loop(
                sc,
                tname,
                ctrl,
                seed=seed,
                rate=rate,
                duration=args.duration,
                delay=args.delay,
                record=record,
                gains_name=gains.name,
            )
            results.append(r)
            if record:
                plotted.append(r)
            progress.advance(f"{sc.name} {tname} {cname} seed {seed}")
        rows.append(_row(results, sc, gains))
    force_rows: list[dict[str, Any]] = []
    for sc, fname, cname, rate, seeds in force_plan:
        results = []
        for seed in seeds:
            ctrl = build_controller(cname, gains, sc, rate)
            r = force_loop(
                sc, fname, ctrl, seed=seed, rate=rate, duration=args.duration, delay=args.delay,  # type: ignore[arg-type]
                gains_name=gains.name,
            )  # fmt: skip
            results.append(r)
            progress.advance(f"{sc.name} {fname} {cname} seed {seed}")
        force_rows.append(_row(results, sc, gains))
    progress.close()
    mc_rows = []
    if args.monte_carlo and ctrl_names:
        mc_rows = _monte_carlo(args, scenarios, ctrl_names, gains)
    if rows:
        print(table(rows))
    if force_rows:
        if rows:
            print()
        print("Force control (errors in N, on the true specimen force):")
        print(table(force_rows, FORCE_COLUMNS))
        broke = [r for r in force_rows if r["specimen_failed"]]
        for r in broke:
            print(f"  specimen failed: {r['scenario']} / {r['trajectory']} / {r['controller']} in "
                  f"{r['specimen_failed']} of {len(r['seeds'])} seeds")  # fmt: skip
    by_name = {sc.name: sc for sc in scenarios}
    diverged = [row for row in rows if not math.isfinite(row["mu_mm"])]
    if diverged:
        print()
        for d in diverged:
            h_ms = 1e3 / (d["rate"] * by_name[d["scenario"]].substeps_at(d["rate"]))
            print(
                f"diverged: {d['scenario']} / {d['trajectory']} / {d['controller']} (gains {d['gains']}, "
                f"{d['rate']:g} Hz): the simulated state became non-finite: the closed loop is unstable, or the "
                f"plant is too stiff for RK4 steps of {h_ms:.3g} ms (raise [scenario] substeps)"
            )
    note = paper_note(rows)
    if note:
        print()
        print(note)
    if mc_rows:
        print()
        print(
            f"Monte Carlo: {args.monte_carlo} plants, +-{mc_rows[0]['spread'] * 100:.0f}% on "
            f"{', '.join(mc_rows[0]['parameters'])} (mu over stable runs)"
        )
        print(table(mc_rows, MC_COLUMNS))
    diverged_f = [row for row in force_rows if not math.isfinite(row["mu_N"])]
    for d in diverged_f:
        print(f"diverged: {d['scenario']} / {d['trajectory']} / {d['controller']} (gains {d['gains']}): the "
              "simulated state became non-finite")  # fmt: skip
    if args.json is not None:
        write_output("--json", args.json, json.dumps(rows + force_rows + mc_rows, indent=2) + "\n")
    if args.plot is not None and not plotted:
        print("--plot: not written: it shows position runs, and none ran", file=sys.stderr)
    if args.plot is not None and plotted:
        plot(plotted, args.plot, title=f"{plotted[0].scenario} / {plotted[0].trajectory} / gains {gains.name}")
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def _row(results: list[RunResult], sc: Scenario, gains: GainSet) -> dict[str, Any]:
    r0 = results[0]
    row: dict[str, Any] = {
        "kind": "run",
        "mode": r0.mode,
        "scenario": sc.name,
        "trajectory": r0.trajectory,
        "controller": r0.controller,
        "gains": gains.name,
        "rate": r0.rate,
        "duration": r0.duration,
        "seeds": [r.seed for r in results],
    }
    keys = r0.metrics.as_dict().keys()
    for k in keys:
        vals = [r.metrics.as_dict()[k] for r in results]
        row[k] = statistics.fmean(vals)
        if len(vals) > 1:
            row[k + "_std"] = statistics.stdev(vals)
    row["wall_s"] = statistics.fmean(r.wall_s for r in results)
    if r0.mode == "force":
        row["specimen_failed"] = sum(r.specimen_failed for r in results)
    return row


MC_COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("trajectory", "trajectory", "{}"),
    ("controller", "controller", "{}"),
    ("n", "plants", "{}"),
    ("mu_p50_mm", "mu p50 mm", "{:.4f}"),
    ("mu_p95_mm", "mu p95 mm", "{:.4f}"),
    ("mu_max_mm", "mu max mm", "{:.4f}"),
    ("unstable", "unstable", "{}"),
    ("saturated", "saturated", "{}"),
    ("plant_runs_per_s", "runs/s", "{:.0f}"),
)


def _fraction(progress: Progress, what: str) -> Callable[[int, int], None]:
    def show(k: int, n: int) -> None:
        progress.fraction(k / n, what)

    return show


def _monte_carlo(
    args: argparse.Namespace, scenarios: list[Scenario], ctrl_names: list[str], gains: GainSet
) -> list[dict[str, Any]]:
    rows = []
    jobs = [(sc, t, c) for sc in scenarios for t in _trajectories(sc, args.trajectory) for c in ctrl_names]
    progress = Progress(len(jobs), "monte carlo", quiet=args.quiet)
    for sc, tname, cname in jobs:
        rate = args.rate or sc.rate
        plants = spread_plants(sc, args.monte_carlo, args.spread)
        ctrl = build_controller(cname, gains, sc, rate, vector=True)
        res = batch(
            sc,
            tname,
            ctrl,
            plants,
            seed=sc.monte_carlo.seed,
            rate=rate,
            duration=args.duration,
            delay=args.delay,
            progress=_fraction(progress, cname),
        )
        progress.advance(cname)
        row = {
            "kind": "monte_carlo",
            "scenario": sc.name,
            "trajectory": tname,
            "controller": cname,
            "gains": gains.name,
            "spread": args.spread or sc.monte_carlo.spread,
            "parameters": list(sc.monte_carlo.parameters),
            **summarize_batch(res),
        }
        rows.append(row)
    progress.close()
    return rows
