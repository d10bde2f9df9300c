"""``hild excite``: an identification run: check the excitation against the limits, play it, record it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hild.cli.common import Progress, nonneg_int, positive_float
from hild.errors import ConfigError
from hild.ident.config import load_config
from hild.ident.experiment import simulate_excitation
from hild.ident.plan import plan_excitation
from hild.scenario import load_scenario


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "excite",
        help="identification run: a chirp or multisine excitation, checked against the limits, recorded",
        description="Build the excitation of an identification run from a config ([excite] and [limits]), "
        "check it on the nominal model against the limits, and play it: closed loop with a safe controller "
        "tracking it, or open loop as a small command. --simulate plays it on the scenario's true plant "
        "(with its noise and valve "
        "lag) and writes the recording; on a rig the daemon plays the same profile.",
    )
    p.add_argument("--config", default="excite", metavar="NAME|PATH", help="excitation config (default: excite)")
    p.add_argument(
        "--scenario",
        default="realistic",
        metavar="NAME|PATH",
        help="nominal model for the check; its true plant for --simulate (default: realistic)",
    )
    p.add_argument("--kind", choices=("multisine", "chirp"), default=None, help="override excite.kind")
    p.add_argument("--amplitude", type=positive_float, default=None, metavar="M", help="override excite.amplitude [m]")
    p.add_argument("--f-lo", type=positive_float, default=None, metavar="HZ", help="override excite.f_lo")
    p.add_argument("--f-hi", type=positive_float, default=None, metavar="HZ", help="override excite.f_hi")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="override excite.duration")
    p.add_argument("--open-loop", action="store_true", help="play the shape as the valve command, no position loop")
    p.add_argument(
        "--amplitude-v",
        type=positive_float,
        default=None,
        metavar="V",
        help="open-loop peak command [V] (override excite.amplitude_v)",
    )
    p.add_argument("--simulate", action="store_true", help="play it on the scenario's true plant and record it")
    p.add_argument("--check", action="store_true", help="only check it against the limits and print the peaks")
    p.add_argument("--out", type=Path, default=None, metavar="REC.csv|REC.parquet", help="recording to write")
    p.add_argument("--seed", type=nonneg_int, default=1, help="noise seed of the simulation (default: 1)")
    p.add_argument(
        "--with-load",
        action="store_true",
        help="let the scenario's load profile act during the run (unmeasured: it biases identification)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.amplitude_v is not None and not args.open_loop:
        raise ConfigError("--amplitude-v is the open-loop command amplitude: give --open-loop with it")
    if not (args.simulate or args.check):
        raise ConfigError(
            "give --simulate (play it on the scenario's plant and record it) or --check (limits only); "
            "on a rig the daemon plays the profile"
        )
    if args.simulate and args.out is None:
        raise ConfigError("--simulate needs --out REC.csv or REC.parquet")
    if args.out is not None and args.out.suffix.lower() not in (".csv", ".parquet"):
        raise ConfigError(f"--out {args.out}: expected a .csv or .parquet path")
    overrides = {
        "kind": args.kind,
        "amplitude": args.amplitude,
        "f_lo": args.f_lo,
        "f_hi": args.f_hi,
        "duration": args.duration,
        "amplitude_v": args.amplitude_v,
    }
    cfg = load_config(args.config, overrides)
    sc = load_scenario(args.scenario)
    plan = plan_excitation(cfg, sc.nominal, sc.rate, open_loop=args.open_loop, y0=sc.initial_position)
    print(f"{plan.description}; predicted on the nominal model of {sc.name}:", file=sys.stderr)
    for line in plan.prediction.lines():
        print(f"  {line}", file=sys.stderr)
    print(f"  inside the limits (margin x{plan.limits.margin:g})", file=sys.stderr)
    if not args.simulate:
        return 0
    controller = plan.controller(sc.nominal, sc.rate) if plan.closed_loop else None
    progress = Progress(1, "excite", quiet=args.quiet)
    rec = simulate_excitation(
        sc,
        plan.excitation,
        controller,
        seed=args.seed,
        rate=sc.rate,
        with_load=args.with_load,
        progress=lambda k, n: progress.fraction(k / n),
    )
    progress.advance()
    progress.close()
    rec.meta["config"] = cfg.source
    rec.write(args.out)
    print(f"wrote {args.out}: {rec.n} samples at {rec.rate:g} Hz", file=sys.stderr)
    return 0
