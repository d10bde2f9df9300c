"""``hild excite``: an identification run: check the excitation against the limits, play it, record it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hild.cli.common import Progress, nonneg_int, positive_float
from hild.errors import ConfigError
from hild.ident.config import load_config
from hild.ident.experiment import safe_controller, simulate_excitation
from hild.ident.limits import check, predict_closed_loop, predict_open_loop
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
    p.add_argument(
        "--config", default="excite", metavar="NAME|PATH", help="excitation config (default: excite)"
    )
    p.add_argument(
        "--scenario",
        default="realistic",
        metavar="NAME|PATH",
        help="nominal model for the check; its true plant for --simulate (default: realistic)",
    )
    p.add_argument("--kind", choices=("multisine", "chirp"), default=None, help="override excite.kind")
    p.add_argument(
        "--amplitude", type=positive_float, default=None, metavar="M", help="override excite.amplitude [m]"
    )
    p.add_argument("--f-lo", type=positive_float, default=None, metavar="HZ", help="override excite.f_lo")
    p.add_argument("--f-hi", type=positive_float, default=None, metavar="HZ", help="override excite.f_hi")
    p.add_argument(
        "--duration", type=positive_float, default=None, metavar="S", help="override excite.duration"
    )
    p.add_argument(
        "--open-loop", action="store_true", help="play the shape as the valve command, no position loop"
    )
    p.add_argument(
        "--amplitude-v",
        type=positive_float,
        default=None,
        metavar="V",
        help="open-loop peak command [V] (override excite.amplitude_v)",
    )
    p.add_argument(
        "--simulate", action="store_true", help="play it on the scenario's true plant and record it"
    )
    p.add_argument(
        "--check", action="store_true", help="only check it against the limits and print the peaks"
    )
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
    rate = sc.rate
    if cfg.values["f_hi"] >= 0.45 * rate:
        raise ConfigError(
            f"excite.f_hi = {cfg.values['f_hi']:g} Hz: must stay below 0.45 x the {rate:g} Hz rate"
        )
    if args.open_loop:
        excitation = cfg.open_loop()
        pred = predict_open_loop(excitation, sc.nominal, rate, sc.initial_position)
        what = f"open-loop {cfg.values['kind']} of {excitation.amplitude_v:g} V"
    else:
        excitation = cfg.profile()  # type: ignore[assignment]
        pred = predict_closed_loop(excitation, sc.nominal, rate)  # type: ignore[arg-type]
        what = f"closed-loop {cfg.values['kind']} of {cfg.values['amplitude'] * 1e3:g} mm"
    band = f"{cfg.values['f_lo']:g}-{cfg.values['f_hi']:g} Hz over {cfg.values['duration']:g} s"
    print(f"{what}, {band}; predicted on the nominal model of {sc.name}:", file=sys.stderr)
    for line in pred.lines():
        print(f"  {line}", file=sys.stderr)
    check(pred, cfg.limits, sc.nominal, what)
    print(f"  inside the limits (margin x{cfg.limits.margin:g})", file=sys.stderr)
    if not args.simulate:
        return 0
    controller = None
    if not args.open_loop:
        v = cfg.values
        controller = safe_controller(v["controller"], v["gains"], v["gain_scale"], sc.nominal, rate)
    progress = Progress(1, "excite", quiet=args.quiet)
    rec = simulate_excitation(
        sc,
        excitation,
        controller,
        seed=args.seed,
        rate=rate,
        with_load=args.with_load,
        progress=lambda k, n: progress.fraction(k / n),
    )
    progress.advance()
    progress.close()
    rec.meta["config"] = cfg.source
    rec.write(args.out)
    print(f"wrote {args.out}: {rec.n} samples at {rec.rate:g} Hz", file=sys.stderr)
    return 0
