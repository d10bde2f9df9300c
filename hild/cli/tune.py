"""``hild tune``: tune the controllers' gains on the identified model, then check them against the current
ones. A force law (``--controller eso-force`` or ``pid-force``) is tuned on the model's specimen, on the force
references of the scenario (default ``specimen``); a model without a ``[specimen]`` is refused for it."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from hild.cli.common import (
    MAX_DELAY,
    MAX_DURATION_S,
    MAX_PLANTS,
    Progress,
    bounded_float,
    bounded_int,
    check_batch,
    check_output,
    fraction,
    write_output,
)
from hild.commission.model import Model, load_model
from hild.commission.tune import (
    FORCE_WEIGHTS,
    Evaluation,
    Tuner,
    TuneSpec,
    force_trajectories,
    get_gain,
    spread_specimen,
)
from hild.commission.tune_check import (
    COLUMNS,
    FORCE_COLUMNS,
    Variant,
    check,
    force_check,
    monte_carlo_plants,
    tuning_scenario,
)
from hild.errors import ConfigError
from hild.model.controllers import FORCE_NAMES, NAMES, REGISTRY
from hild.model.gains import GainSet, gains_to_toml, load_gains
from hild.model.report import table
from hild.model.params import PlantParams
from hild.model.scenario import Scenario, load_scenario
from hild.tables import Section

#: Most cost evaluations per controller (each runs --plants plants on every trajectory of the cost).
MAX_EVALUATIONS = 2000
#: A force law's defaults: its runs cost 1.6x a position law's (the specimen, the load cell), so fewer plants
#: and shorter runs keep a tuning with the defaults near a position law's time.
FORCE_PLANTS = 32
FORCE_DURATION_S = 3.0
FORCE_SCENARIO = "specimen"


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of trajectory names")
    return names


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "tune",
        help="tune the controllers' gains on the identified model by Monte Carlo; report against the current",
        description="Optimise each controller's gains (a scaling search, then a compass search, in log-gains, "
        "candidates evaluated side by side) on a Monte Carlo cost: p95 of mu, max error and command chatter on "
        "a sine, a square and a chirp across the band over plants spread around the model, "
        "saturation and instability penalties, stability required with extra loop delay. Writes the gains "
        "file and a report against the starting gains.",
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|PATH",
        help="trajectories, load, rate and spread; its true plant is the evaluation plant of the check "
        f"(default: realistic; {FORCE_SCENARIO} for a force law)",
    )
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="model file from hild identify (default: tune on the scenario's nominal model)",
    )
    p.add_argument(
        "--controller",
        default="eso-bsmc",
        choices=(*NAMES, *FORCE_NAMES, "all"),
        help="all: every position law with a SEARCH and gains in --gains; a force law (eso-force, pid-force) "
        "is tuned on the model's [specimen] and the scenario's force references",
    )
    p.add_argument("--gains", default="tuned", metavar="NAME|PATH", help="starting (current) gains (default: tuned)")
    p.add_argument(
        "--trajectory",
        type=_names,
        default=None,
        metavar="A,B",
        help="trajectories of the cost (default: sine,square,chirp; a chirp's sweep is fitted into --duration; "
        "a force law: the scenario's [force_trajectories] and band-mid, a sine at their geometric mean)",
    )
    p.add_argument(
        "--plants",
        type=bounded_int(1, MAX_PLANTS),
        default=None,
        help=f"Monte Carlo plants inside the optimiser, at most {MAX_PLANTS} (default 48; {FORCE_PLANTS} for a "
        "force law)",
    )
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, MAX_DURATION_S, "s"),
        default=None,
        metavar="S",
        help=f"seconds per optimiser run, at most {MAX_DURATION_S:g} (default 5; {FORCE_DURATION_S:g} for a "
        "force law)",
    )
    p.add_argument(
        "--evaluations",
        type=bounded_int(1, MAX_EVALUATIONS),
        default=40,
        help=f"cost evaluations per controller, at most {MAX_EVALUATIONS}",
    )
    p.add_argument(
        "--spread",
        type=fraction,
        default=None,
        metavar="REL",
        help="parameter spread, +-REL (default: the scenario's); widened to the identified intervals",
    )
    p.add_argument(
        "--delay",
        type=bounded_int(0, MAX_DELAY),
        default=2,
        metavar="SAMPLES",
        help=f"required delay margin, at most {MAX_DELAY}",
    )
    p.add_argument(
        "--check-plants",
        type=bounded_int(1, MAX_PLANTS),
        default=128,
        help=f"plants of the final Monte Carlo check, at most {MAX_PLANTS}",
    )
    p.add_argument(
        "--check-trajectories",
        type=_names,
        default=None,
        metavar="A,B",
        help="trajectories of the final check (default: every trajectory of the cost, plus multisine)",
    )
    p.add_argument(
        "--check-duration",
        type=bounded_float(0.0, MAX_DURATION_S, "s"),
        default=None,
        metavar="S",
        help="seconds per run of the final check (default: the scenario's)",
    )
    p.add_argument(
        "--trade-tracking",
        action="store_true",
        help="let the cost buy chatter and delay margin with tracking error (by default a gain vector whose "
        "median or p95 mean error on any trajectory is above the starting gains' pays for every %% above)",
    )
    p.add_argument("--no-check", action="store_true", help="skip the final check")
    p.add_argument("--out", type=Path, default=None, metavar="GAINS.toml", help="write the tuned gain set")
    p.add_argument("--report", type=Path, default=None, metavar="REPORT.txt", help="write the report")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the report rows as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_output("--out", args.out, (".toml",))
    check_output("--report", args.report)
    check_output("--json", args.json)
    force = args.controller in FORCE_NAMES
    if force:
        return run_force(args)
    args.scenario = args.scenario or "realistic"
    args.trajectory = args.trajectory or TuneSpec.trajectories
    args.plants = args.plants or 48
    args.duration = 5.0 if args.duration is None else args.duration
    sc = load_scenario(args.scenario)
    if args.check_duration is not None:
        sc = sc.with_overrides(duration=args.check_duration)
    check_batch(args.plants, args.duration, sc.rate, "--plants")
    if not args.no_check:
        check_batch(args.check_plants, sc.duration, sc.rate, "--check-plants")
    for name in (*args.trajectory, *(args.check_trajectories or ())):
        sc.trajectory_named(name)
    model = load_model(args.model) if args.model is not None else None
    tsc = tuning_scenario(sc, model)
    spread = sc.monte_carlo.spread if args.spread is None else args.spread
    start = load_gains(args.gains)
    names = (
        [n for n in start.available() if REGISTRY.mode_of(n) == "position" and REGISTRY[n].search]
        if args.controller == "all"
        else [args.controller]
    )
    for cname in names:
        start.for_controller(cname)  # refused before any tuning if the set has no gains for it
    tuned = dict(start.gains)
    lines: list[str] = []
    summary: dict[str, Any] = {}
    for cname in names:
        spec = TuneSpec(
            cname,
            args.trajectory,
            args.plants,
            args.duration,
            args.delay,
            args.evaluations,
            keep_tracking=not args.trade_tracking,
        )
        plants = monte_carlo_plants(sc, model, args.plants, spread, spec.seed)
        tuner, best, wall = _tune(args, tsc, start.for_controller(cname), spec, plants)
        tuned[cname] = best.gains
        gains_txt = _gains_change(cname, start.for_controller(cname), best.gains)
        lines.append(
            f"{cname}: cost {tuner.start_eval.cost:.3f} -> {best.cost:.3f} after {len(tuner.history)} "
            f"evaluations in {wall:.0f} s; {gains_txt}"
        )
        summary[cname] = _summary(tuner, best, wall)
    result = _write_gains(args, sc, tuned)
    rows: list[dict[str, Any]] = []
    if not args.no_check:
        rows = _check(args, sc, tsc, model, start, result, names, spread)
    text = "\n".join(lines)
    if rows:
        text += (
            f"\n\nCheck. 'current': the gains of {start.source or start.name}; 'tuned': these; each on the "
            f"nominal model of {sc.name} or on the identified one. mu, max, chatter: on the true plant of "
            f"{sc.name}, mean "
            f"of 3 seeds, {sc.duration:g} s. MC: {args.check_plants} plants around the "
            f"{'identified' if model else 'nominal'} model (+-{spread:.0%}, {sc.duration:g} s), "
            f"p95 of mu over "
            f"stable runs; '+delay': with {args.delay} extra samples of loop delay.\n" + table(rows, COLUMNS)
        )
    return _emit(args, text, summary, rows)


def _tune(
    args: argparse.Namespace, sc: Scenario, start: Section, spec: TuneSpec, plants: PlantParams
) -> tuple[Tuner, Evaluation, float]:
    """One law tuned from the gains ``start`` behind a progress bar: the tuner, its best evaluation and the wall
    time [s]."""
    progress = Progress(args.evaluations + 1, f"tune {spec.controller}", quiet=args.quiet)
    t0 = time.perf_counter()

    def report(i: int, cost: float) -> None:
        progress.advance(f"evaluation {i}, cost {cost:.3f}")

    tuner = Tuner(sc, start, spec, plants, progress=report)
    progress.advance(f"start cost {tuner.start_eval.cost:.3f}")
    best = tuner.run()
    progress.close()
    return tuner, best, time.perf_counter() - t0


def _gains_change(cname: str, before: Section, after: Section) -> str:
    """Each searched gain of ``cname`` before -> after, as the report's line gives them."""
    return ", ".join(f"{p.name} {get_gain(before, p):.4g} -> {get_gain(after, p):.4g}" for p in REGISTRY[cname].search)


def _summary(tuner: Tuner, best: Evaluation, wall: float) -> dict[str, object]:
    """One law's tuning as the JSON report's ``tuning`` gives it."""
    return {
        "start_cost": tuner.start_eval.cost,
        "cost": best.cost,
        "evaluations": len(tuner.history),
        "wall_s": wall,
        "start": tuner.start_eval.per_trajectory,
        "tuned": best.per_trajectory,
    }


def _what(args: argparse.Namespace, sc: Scenario) -> str:
    """What the gains were tuned on, for the report and the gains file."""
    return f"model {args.model.name}" if args.model is not None else f"the nominal model of {sc.name}"


def _write_gains(args: argparse.Namespace, sc: Scenario, tuned: dict[str, Section]) -> GainSet:
    """The tuned gain set, written to ``--out`` if given."""
    result = GainSet("tuned-" + sc.name, tuned, str(args.out or ""))
    if args.out is not None:
        what = _what(args, sc)
        write_output("--out", args.out, gains_to_toml(result, f"Tuned by hild tune on {what}, scenario {sc.name}"))
        print(f"wrote {args.out}", file=sys.stderr)
    return result


def _emit(args: argparse.Namespace, text: str, summary: dict[str, Any], rows: list[dict[str, Any]]) -> int:
    """The report printed, and written to ``--report`` and (with the tuning) ``--json`` where given."""
    print(text)
    if args.report is not None:
        args.report.write_text(text + "\n")
    if args.json is not None:
        args.json.write_text(json.dumps({"tuning": summary, "check": rows}, indent=2, default=str) + "\n")
    return 0


def _variants(
    cname: str, current: Section, identified: Section, tuned: Section, sc: Scenario, model: Model | None
) -> list[Variant]:
    """The check's variants of one law: the current gains on the nominal model and (with a model, as
    ``identified``, the current gains as run on it) on the identified one, and the tuned gains on the model they
    were tuned on."""
    nominal = model.nominal if model is not None else sc.nominal
    return [
        Variant(f"{cname} current / nominal", cname, current, sc.nominal),
        *([Variant(f"{cname} current / identified", cname, identified, nominal)] if model is not None else []),
        Variant(f"{cname} tuned / " + ("identified" if model is not None else "nominal"), cname, tuned, nominal),
    ]


def _check(
    args: argparse.Namespace,
    sc: Scenario,
    tsc: Scenario,
    model: Model | None,
    start: GainSet,
    result: GainSet,
    names: list[str],
    spread: float,
) -> list[dict[str, Any]]:
    trajectories = args.check_trajectories or tuple(dict.fromkeys((*args.trajectory, "multisine")))
    variants = []
    for cname in names:
        current = start.for_controller(cname)
        variants += _variants(cname, current, current, result.for_controller(cname), sc, model)
    plants = monte_carlo_plants(sc, model, args.check_plants, spread, seed=23)
    progress = Progress(len(variants) * len(trajectories), "check", quiet=args.quiet)
    rows = check(variants, sc, tsc, plants, trajectories, delay=args.delay, progress=lambda w: progress.advance(w))
    progress.close()
    return rows


def run_force(args: argparse.Namespace) -> int:
    """``hild tune --controller eso-force|pid-force``: the force law on the model's specimen."""
    cname = args.controller
    model = load_model(args.model) if args.model is not None else None
    if model is not None and model.specimen is None:
        raise ConfigError(
            f"--model {args.model}: no [specimen]: a force law is tuned on a model identified from a recording "
            f"with the load cell's force (a column f_N: hild excite on a rig with a specimen, then hild identify); "
            f"this model has only the hydraulics"
        )
    sc = load_scenario(args.scenario or FORCE_SCENARIO)
    if sc.specimen is None and model is None:
        raise ConfigError(
            f"--scenario {sc.name}: no [specimen] and no --model with one: nothing for force law {cname!r} to load"
        )
    if args.check_duration is not None:
        sc = sc.with_overrides(duration=args.check_duration)
    trajectories = args.trajectory or force_trajectories(sc)
    for name in (*trajectories, *(args.check_trajectories or ())):
        if name != "band-mid":
            sc.force_trajectory_named(name)
    plants_n = args.plants or FORCE_PLANTS
    duration = FORCE_DURATION_S if args.duration is None else args.duration
    check_batch(plants_n, duration, sc.rate, "--plants")
    if not args.no_check:
        check_batch(args.check_plants, sc.duration, sc.rate, "--check-plants")
    tsc = tuning_scenario(sc, model)
    spread = sc.monte_carlo.spread if args.spread is None else args.spread
    start_set = load_gains(args.gains)
    current = start_set.for_controller(cname)
    spec_m = tsc.specimen
    assert spec_m is not None
    start = current
    if "specimen_stiffness" in type(current).model_fields:
        # the law's model of the specimen is the identified one (a model, not a gain: not searched)
        start = current.replace(specimen_stiffness=float(spec_m.k), specimen_damping=float(spec_m.c))
    spec = TuneSpec(
        cname,
        tuple(trajectories),
        plants_n,
        duration,
        args.delay,
        args.evaluations,
        weights=FORCE_WEIGHTS,
        keep_tracking=not args.trade_tracking,
    )
    plants = monte_carlo_plants(sc, model, plants_n, spread, spec.seed)
    k_rel = max(spread, model.uncertainty.get("specimen_k", 0.0) if model is not None else 0.0)
    tune_sc = spread_specimen(tsc, k_rel, plants_n, spec.seed)
    tuner, best, wall = _tune(args, tune_sc, start, spec, plants)
    gains_txt = _gains_change(cname, current, best.gains)
    lines = [
        f"{cname}: cost {tuner.start_eval.cost:.3f} -> {best.cost:.3f} after {len(tuner.history)} evaluations in "
        f"{wall:.0f} s on {_what(args, sc)} with specimen k_s {float(spec_m.k):.6g} N/m (plants' k_s "
        f"+-{k_rel:.0%}); {gains_txt}"
    ]
    tuned = dict(start_set.gains)
    tuned[cname] = best.gains
    _write_gains(args, sc, tuned)
    rows: list[dict[str, Any]] = []
    if not args.no_check:
        variants = _variants(cname, current, start, best.gains, sc, model)
        check_plants = monte_carlo_plants(sc, model, args.check_plants, spread, seed=23)
        check_sc = spread_specimen(tsc, k_rel, args.check_plants, 23)
        trajs = tuple(args.check_trajectories or trajectories)
        bar = Progress(len(variants) * len(trajs), "check", quiet=args.quiet)
        rows = force_check(
            variants, sc, check_sc, check_plants, trajs, delay=args.delay, progress=lambda w: bar.advance(w)
        )
        bar.close()
    text = "\n".join(lines)
    if rows:
        text += (
            f"\n\nCheck. 'current': the gains of {start_set.source or start_set.name}; 'tuned': these. mu, max, "
            f"chatter: on the true plant and specimen of {sc.name}, mean of 3 seeds, {sc.duration:g} s, errors in N. "
            f"MC: {args.check_plants} plants around the {'identified' if model else 'nominal'} model and its "
            f"specimen (+-{spread:.0%}, k_s +-{k_rel:.0%}), p95 of mu over stable runs; '+delay': with {args.delay} "
            f"extra samples of loop delay.\n" + table(rows, FORCE_COLUMNS)
        )
    return _emit(args, text, {cname: _summary(tuner, best, wall)}, rows)
