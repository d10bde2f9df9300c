"""``hild excite``: an identification run: check the excitation against the limits, play it, record it."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hild import extras
from hild.cli.common import Progress, check_dbc, check_output, check_timed_cycles, field_type, seed, writing
from hild.commission.config import ExciteConfig, ExciteSection, load_config
from hild.commission.experiment import simulate_excitation
from hild.commission.grid import MAX_FILL
from hild.commission.plan import ExcitationPlan, plan_excitation
from hild.errors import ConfigError, RecordingError
from hild.model.scenario import load_scenario

if TYPE_CHECKING:
    from hild.daemon.config import DaemonConfig

MODES = ("check", "simulate", "sim", "run")


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "excite",
        help="identification run: a chirp or multisine excitation, checked against the limits, recorded",
        description="Build the excitation of an identification run from an excitation config ([excite] and "
        "[limits]), check it on the nominal model against the limits, and play it: closed loop with a safe "
        "controller tracking it, or open loop as a small command. --sim and --run play it through the daemon "
        "(checked first against the daemon config's [safety] limits, following error included) and record "
        "the daemon's own rows: --sim against the embedded plant emulator on the virtual bus (as hild sim), "
        "--run on the configured bus (a rig, or vcan0 with hild-sim on the other end). --simulate plays it "
        "offline on the scenario's true plant; --check only checks.",
    )
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true", help="only check it against the limits and print the peaks")
    mode.add_argument("--simulate", action="store_true", help="offline: play it on the scenario's true plant")
    mode.add_argument("--sim", action="store_true", help="through the daemon against the embedded emulator")
    mode.add_argument("--run", action="store_true", help="through the daemon on the configured CAN bus")
    p.add_argument(
        "--excite", default="excite", metavar="NAME|PATH", help="excitation config (default: the shipped excite)"
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="NAME|PATH",
        help="daemon config whose [safety] limits, model and rate apply (default: sim for --sim, rig for --run; "
        "none for --check and --simulate: the excitation config's [limits] only)",
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|PATH",
        help="the emulated plant and nominal model (--sim, default: the daemon config's [sim] scenario); the "
        "nominal model and true plant offline (--check, --simulate; default: realistic). Not with --run: a rig's "
        "model is the daemon config's control.model",
    )
    p.add_argument("--kind", choices=("multisine", "chirp"), default=None, help="override excite.kind")
    # each bounded as the [excite] key it replaces, so that the option, not the file's key, is named
    p.add_argument(
        "--amplitude", type=field_type(ExciteSection, "amplitude"), default=None, metavar="M",
        help="override excite.amplitude [m]",
    )  # fmt: skip
    p.add_argument(
        "--f-lo", type=field_type(ExciteSection, "f_lo"), default=None, metavar="HZ", help="override excite.f_lo"
    )
    p.add_argument(
        "--f-hi", type=field_type(ExciteSection, "f_hi"), default=None, metavar="HZ", help="override excite.f_hi"
    )
    p.add_argument(
        "--duration", type=field_type(ExciteSection, "duration"), default=None, metavar="S",
        help="override excite.duration",
    )  # fmt: skip
    p.add_argument("--open-loop", action="store_true", help="play the shape as the valve command, no position loop")
    p.add_argument(
        "--amplitude-v",
        type=field_type(ExciteSection, "amplitude_v"),
        default=None,
        metavar="V",
        help="open-loop peak command [V] (override excite.amplitude_v)",
    )
    p.add_argument("--out", type=Path, default=None, metavar="REC.csv|REC.parquet", help="recording to write")
    p.add_argument(
        "--can-log", type=Path, default=None, metavar="PATH.log", help="--sim: every CAN frame in candump format"
    )
    p.add_argument(
        "--fast",
        action="store_true",
        help="--sim: the lock-step loop on a simulated clock, as fast as it computes (repeatable, no stalls of "
        "the host; the candump log's timestamps are that clock's)",
    )
    p.add_argument("--seed", type=seed, default=1, help="noise seed of the simulation, 0 to 2**32-1 (default: 1)")
    p.add_argument(
        "--with-load",
        action="store_true",
        help="let the scenario's load profile act during the run (unmeasured: it biases identification)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _mode(args: argparse.Namespace) -> str:
    return next(m for m in MODES if getattr(args, m))


def _check_options(args: argparse.Namespace, mode: str) -> None:
    if args.amplitude_v is not None and not args.open_loop:
        raise ConfigError("--amplitude-v is the open-loop command amplitude: give --open-loop with it")
    if mode != "check" and args.out is None:
        raise ConfigError(f"--{mode} needs --out REC.csv or REC.parquet")
    check_output("--out", args.out, (".csv", ".parquet"))
    if args.out is not None and args.out.suffix.lower() == ".parquet":
        extras.require("--out REC.parquet", "commission", ("pyarrow",))
    if args.can_log is not None and (mode != "sim" or args.can_log.suffix != ".log"):
        raise ConfigError(f"--can-log {args.can_log}: a .log path, with --sim only (on a bus, log it with candump -L)")
    check_output("--can-log", args.can_log)
    if mode == "run" and args.scenario is not None:
        raise ConfigError("--scenario is not for --run: a rig's nominal model is the daemon config's control.model")
    if args.fast and mode != "sim":
        raise ConfigError("--fast is for --sim: a bus runs on the real clock")
    if mode == "run" and args.with_load:
        raise ConfigError("--with-load is for the simulations: a rig's load is whatever acts on it")


def run(args: argparse.Namespace) -> int:
    mode = _mode(args)
    _check_options(args, mode)
    overrides = {
        "kind": args.kind,
        "amplitude": args.amplitude,
        "f_lo": args.f_lo,
        "f_hi": args.f_hi,
        "duration": args.duration,
        "amplitude_v": args.amplitude_v,
    }
    excite = load_config(args.excite, overrides)
    if mode in ("sim", "run") or (mode == "check" and args.config is not None):
        return _through_daemon(args, mode, excite)
    if args.config is not None:
        raise ConfigError("--config (a daemon config) is for --check, --sim and --run; --simulate runs no daemon")
    sc = load_scenario(args.scenario or "realistic")
    check_timed_cycles(excite.values["duration"], sc.rate, _duration_source(args, excite), until_stopped=False)
    plan = plan_excitation(
        excite, sc.nominal, sc.rate, open_loop=args.open_loop, y0=sc.initial_position, specimen=sc.specimen
    )
    _print_plan(plan, f"the nominal model {'and the specimen ' if sc.specimen is not None else ''}of {sc.name}")
    if mode == "check":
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
    rec.meta["config"] = excite.source
    with writing("--out", args.out):
        rec.write(args.out)
    print(f"wrote {args.out}: {rec.n} samples at {rec.rate:g} Hz", file=sys.stderr)
    return 0


def _duration_source(args: argparse.Namespace, excite: ExciteConfig) -> str:
    return "--duration" if args.duration is not None else f"{excite.source}: excite.duration"


def _print_plan(plan: ExcitationPlan, model: str) -> None:
    print(f"{plan.description}; predicted on {model}:", file=sys.stderr)
    for line in plan.prediction.lines():
        print(f"  {line}", file=sys.stderr)
    print(f"  inside the limits (margin x{plan.limits.margin:g})", file=sys.stderr)


def _daemon_config(args: argparse.Namespace, mode: str) -> DaemonConfig:
    from hild.daemon.config import REHEARSAL
    from hild.daemon.config import load_config as load_daemon_config

    name = args.config or ("rig" if mode == "run" else "sim")
    if mode == "run":
        return load_daemon_config(name)
    overrides: dict[str, dict[str, Any]] = {}
    if args.scenario is not None:
        overrides = {"control": {"model": args.scenario}, "sim": {"scenario": args.scenario}}
    if mode == "sim":
        overrides["can"] = {"interface": "virtual", "channel": f"hild-excite-{os.getpid()}"}
    if args.fast:  # a loop that never sleeps gets no real-time priority
        overrides["realtime"] = {"sched_fifo": False, "mlockall": False}
    rehearsal = REHEARSAL if mode == "sim" else None  # as hild sim: none of a rig's records
    cfg = load_daemon_config(name, overrides, rehearsal=rehearsal)
    if mode == "sim" and args.scenario is None and cfg.control.model != cfg.sim.scenario:
        # As in hild sim: the controller's nominal model is the emulated scenario's.
        cfg = load_daemon_config(name, {**overrides, "control": {"model": cfg.sim.scenario}}, rehearsal=rehearsal)
    return cfg


def _through_daemon(args: argparse.Namespace, mode: str, excite: ExciteConfig) -> int:
    from hild.app.excite import SimulatedClock, excite_in_loop, excite_on_bus, plan_for_daemon

    cfg = _daemon_config(args, mode)  # all-or-nothing: nothing is opened before the plan has passed
    check_dbc(cfg.can.dbc, cfg.source, emulator=mode == "sim")  # a bad DBC is a bad config (exit 2), named first
    check_timed_cycles(excite.values["duration"], cfg.loop.rate, _duration_source(args, excite), until_stopped=False)
    scenario = load_scenario(cfg.sim.scenario) if mode == "sim" else None
    start = scenario.initial_position if scenario is not None else None
    drun = plan_for_daemon(excite, cfg, open_loop=args.open_loop, amplitude_v=args.amplitude_v, start_position=start)
    _print_plan(drun.plan, f"{cfg.model.name}, the model of {cfg.source}")
    what = "excursion from the start" if args.open_loop else "tracking error of the safe controller"
    print(
        f"  {what} {drun.following_error * 1e3:.3f} mm, inside safety.following_error "
        f"{cfg.safety.following_error * 1e3:g} mm",
        file=sys.stderr,
    )
    if mode == "check":
        return 0
    total = drun.plan.duration + drun.lead
    check_timed_cycles(total, cfg.loop.rate, f"{excite.source}: excite.duration + lead-in", until_stopped=False)
    lead = f" after a {drun.lead:g} s lead-in (the soft start)" if drun.lead else ""
    print(f"playing {drun.plan.duration:g} s{lead} through the daemon on {_where(cfg, mode)}", file=sys.stderr)
    if mode == "sim":
        assert scenario is not None
        clock = SimulatedClock() if args.fast else None
        result = excite_in_loop(
            drun,
            scenario,
            seed=args.seed,
            with_load=args.with_load,
            can_log=args.can_log,
            clock=clock,
            sleep=clock.sleep if clock is not None else None,
        )
    else:
        result = excite_on_bus(drun)
    rep = result.report
    print(
        f"daemon: {rep.cycles} cycles, {rep.overruns} overruns, {rep.skipped} skipped; {rep.final_state} "
        f"{rep.fault} {rep.reason}".rstrip(),
        file=sys.stderr,
    )
    if args.can_log is not None:
        print(f"wrote {args.can_log}", file=sys.stderr)
    rec = result.recording(f"hild excite --{mode} on {cfg.rig.name}")
    rec.meta["excite_config"] = excite.source
    with writing("--out", args.out):
        rec.write(args.out)
    err = rec.y - rec.yd if rec.yd is not None else np.zeros(1)
    print(
        f"wrote {args.out}: {rec.n} samples at {rec.rate:g} Hz; peak |y - y_d| {np.nanmax(np.abs(err)) * 1e3:.3f} mm, "
        f"{rec.meta['cycles_filled']} skipped cycles filled",
        file=sys.stderr,
    )
    holes = np.flatnonzero(np.isnan(rec.u))
    if holes.size:
        raise RecordingError(
            f"{args.out}: the loop skipped more than {MAX_FILL} cycles in a row ({holes.size} samples missing, the "
            f"first at t = {rec.t[holes[0]]:.3f} s): identification will refuse it; run again on a quieter host"
            + (" or with --fast" if mode == "sim" else "")
        )
    return 0 if rep.exit_code == 0 else rep.exit_code


def _where(cfg: DaemonConfig, mode: str) -> str:
    bus = f"{cfg.can.interface}:{cfg.can.channel}"
    return f"the embedded emulator ({bus}, lock-step)" if mode == "sim" else bus
