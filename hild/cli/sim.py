"""``hild sim``: the daemon with the plant emulator embedded on the in-process virtual CAN bus
(:mod:`hild.app.embedded`); no root, no kernel CAN, no network."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from hild import extras, paths
from hild.app.embedded import simulate_in_loop
from hild.cli import sim_telemetry
from hild.cli.common import (
    EXIT_STATUS_HELP,
    MAX_DURATION_S,
    MAX_TIMED_CYCLES,
    bounded_float,
    check_dbc,
    check_output,
    check_timed_cycles,
    daemon_exit_code,
    field_type,
    model_bounds,
    seed,
    warn_overrides,
    write_output,
    writing,
)
from hild.daemon.config import REHEARSAL, DaemonConfig, LoopConfig, load_config
from hild.daemon.runmetrics import control_window
from hild.errors import ConfigError
from hild.model.controllers import NAMES
from hild.model.scenario import Scenario, load_scenario

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "sim",
        help="the daemon against the embedded plant emulator (no hardware)",
        description="Run the real daemon loop against the plant emulator on python-can's in-process "
        "virtual bus, and report tracking, loop timing and bus figures. " + EXIT_STATUS_HELP,
    )
    p.add_argument("--config", default="sim", metavar="PATH", help="daemon config (default: the shipped sim.toml)")
    p.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|PATH",
        help="scenario of the emulated plant (default: the config's [sim] scenario; the shipped sim.toml's: "
        "realistic); the controller keeps the config's [control] model and the reference its [reference] scenario",
    )
    p.add_argument(
        "--trajectory", default=None, metavar="NAME", help="default: the config's [reference] trajectory (sine)"
    )
    p.add_argument(
        "--controller", default=None, choices=NAMES, help="default: the config's [control] controller (eso-bsmc)"
    )
    p.add_argument(
        "--gains", default=None, metavar="tuned|paper|PATH", help="default: the config's [control] gains (tuned)"
    )
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, MAX_DURATION_S, "s"),
        default=None,
        metavar="S",
        help=f"seconds of control, at most {MAX_DURATION_S:g} (default: the config's)",
    )
    p.add_argument(
        "--rate",
        type=field_type(LoopConfig, "rate"),
        default=None,
        metavar="HZ",
        help="loop rate, {:g}-{:g} Hz as [loop] rate (default: the config's)".format(*model_bounds(LoopConfig, "rate")),
    )
    p.add_argument(
        "--emulator",
        choices=("lockstep", "thread"),
        default=None,
        help="how the emulator runs beside the loop (default: the config's, lockstep)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:TARGET][:KEY=VALUE]...",
        help="inject a fault into the emulator, e.g. silent:position:at=3 (repeatable)",
    )
    p.add_argument("--seed", type=seed, default=None, help="noise seed of the emulator (0 to 2**32-1)")
    p.add_argument(
        "--can-log",
        type=Path,
        default=None,
        metavar="PATH.log",
        help="write every CAN frame of the run in candump's log format",
    )
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the run report as JSON")
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="write the run's telemetry as a Rerun recording (after the run)",
    )
    p.add_argument(
        "--recording",
        type=Path,
        default=None,
        metavar="FILE.csv|FILE.parquet",
        help="write time, command, position, P1, P2 (and the load cell's force, where the rig has one) of the "
        "controlled part of the run: a recording `hild identify` reads",
    )
    p.add_argument(
        "--program",
        default=None,
        metavar="NAME|PATH",
        help="run a test program (configs/programs/NAME.toml or a path) from the first READY, then stop at home",
    )
    p.add_argument(
        "--ctl",
        action="store_true",
        help="take operator commands from `hild ctl` during the run (socket <rig>.sock in the runtime directory)",
    )
    p.add_argument(
        "--runs",
        type=Path,
        default=None,
        metavar="DIR",
        help="record every program run in DIR: <rig>-<program>-<UTC start>.parquet (what `hild identify` reads), "
        "the program file and a JSON of digests and outcome (default: the config's [rig] runs_dir; sim.toml: off)",
    )
    p.add_argument("--telemetry", action="store_true", help="publish telemetry to Zenoh (loopback) while running")
    sim_telemetry.add_options(p)
    p.add_argument(
        "--compare",
        action="store_true",
        help="also run the same controller (model, gains), reference and seed offline (`hild simulate`) on the "
        "emulated plant's scenario, and print both",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    scenario = load_scenario(cfg.sim.scenario)
    faults = _faults(args.fault)
    check_dbc(cfg.can.dbc, cfg.source, emulator=True)
    warn_overrides(cfg)
    program = None
    if args.program is not None:
        from hild.app.programs import checked_program

        folders = None
        if paths.is_path(args.program):  # a path on this command line: its folder
            folder = Path(args.program).resolve().parent
            folders = (folder, folder)
        program = checked_program(cfg, args.program, start=scenario.initial_position, folders=folders)
        cycles = program.reference.duration * cfg.loop.rate
        if args.can_log is not None and args.duration is None and cycles > MAX_TIMED_CYCLES:
            raise ConfigError(
                f"--can-log {args.can_log}: program {program.name} runs {program.reference.duration:g} s "
                f"({cycles:.3g} cycles at {cfg.loop.rate:g} Hz), and the log keeps its frames in memory until the "
                f"run ends: at most {MAX_TIMED_CYCLES} cycles, as a timed run's rows; give --duration S"
            )
    ctl = None
    if args.ctl:
        from hild.paths import runtime_dir

        ctl = runtime_dir() / f"{cfg.rig.name}.sock"
        print(f"hild sim: operator commands on {ctl} (hild ctl --socket {ctl} status)", file=sys.stderr)
    sim = simulate_in_loop(
        cfg,
        scenario,
        faults=faults,
        seed=args.seed,
        can_log=args.can_log,
        telemetry=args.telemetry,
        wait_subscriber_s=args.wait_subscriber,
        program=program,
        ctl_socket=ctl,
        runs_dir=args.runs,
    )
    report, rows, out = sim.report, sim.rows, sim.summary
    if program is not None:
        out["metrics"]["trajectory"] = f"program {program.name}"
    if args.compare:
        out["offline"] = _offline(cfg, scenario, args.seed)
    _print(out)
    if args.json is not None:
        write_output("--json", args.json, json.dumps(out, indent=2) + "\n")
    if args.record is not None:
        from hild.telemetry.ingest import write_rrd

        with writing("--record", args.record):
            write_rrd(args.record, rows, rig=cfg.rig.name)
        print(f"wrote {args.record}", file=sys.stderr)
    if args.recording is not None:
        import numpy as np

        from hild.commission.recording import Recording

        win = control_window(rows, report, cfg.loop.rate, cfg.loop.duration)
        cols = {k: win[k] for k in ("t", "u", "y", "p1", "p2", "yd")}
        if "force" in (win.dtype.names or ()) and win.size and np.isfinite(win["force"]).all():
            cols["f"] = win["force"]  # the load cell's force, on a rig with one (NaN without one: no column)
        rec = Recording.from_rows(cols, source=f"hild sim {cfg.sim.scenario}", meta={"rig": cfg.rig.name})
        with writing("--recording", args.recording):
            rec.write(args.recording)
        print(f"wrote {args.recording}", file=sys.stderr)
    return daemon_exit_code(report)


def config_from_args(args: argparse.Namespace) -> DaemonConfig:
    """The daemon config of a ``hild sim`` run: the config file with the options applied, all checked first.
    Only the options given replace the config's values (``--scenario`` is the emulated plant alone: the
    controller keeps ``[control] model``, the reference ``[reference] scenario``), so ``--config X`` rehearses X's
    own control and reference against the plant it names."""
    if args.can_log is not None and args.can_log.suffix not in (".log", ".asc", ".blf", ".csv", ".trc"):
        raise ConfigError(f"--can-log {args.can_log}: use a .log path (candump format)")
    check_output("--can-log", args.can_log)
    check_output("--json", args.json, stdout=True)
    check_output("--record", args.record, (".rrd",))
    if args.record is not None:
        extras.require("--record", "view", ("rerun",))
    check_output("--recording", args.recording, (".csv", ".parquet"))
    if args.recording is not None and args.recording.suffix.lower() == ".parquet":
        extras.require("--recording FILE.parquet", "commission", ("pyarrow",))
    overrides: dict[str, dict[str, Any]] = {
        "control": {},
        "reference": {},
        "sim": {},
        "can": {"interface": "virtual", "channel": f"hild-sim-{os.getpid()}"},
    }
    if args.scenario is not None:
        overrides["sim"]["scenario"] = args.scenario
    if args.controller is not None:
        overrides["control"]["controller"] = args.controller
    if args.gains is not None:
        overrides["control"]["gains"] = args.gains
    if args.trajectory is not None:
        overrides["reference"]["trajectory"] = args.trajectory
    if args.duration is not None:
        overrides["loop"] = {"duration": args.duration}
    elif args.program is not None or args.ctl:
        overrides["loop"] = {"duration": 0.0}  # until the program is home, or until stopped
    if args.rate is not None:
        overrides.setdefault("loop", {})["rate"] = args.rate
    if args.emulator is not None:
        overrides["sim"]["emulator"] = args.emulator
    sim_telemetry.check_options(args)
    for section, values in sim_telemetry.overrides(args).items():
        overrides.setdefault(section, {}).update(values)
    # hild sim's own virtual bus starts tracking by itself unless its config says otherwise (the model's
    # default is off: a rig moves only on an operator's start)
    given = {k: v for k, v in overrides.items() if v}
    cfg = load_config(args.config, given, defaults={"reference": {"autostart": True}}, rehearsal=REHEARSAL)
    if cfg.loop.duration <= 0 and args.program is None and not args.ctl:
        raise ConfigError(f"{cfg.source}: hild sim needs loop.duration > 0 (or --duration, --program, --ctl)")
    if args.can_log is not None and args.ctl and args.duration is None:  # its frames are kept until the run ends
        raise ConfigError(
            f"--can-log {args.can_log}: a run until stopped (--ctl) would keep its frames without bound; "
            "give --duration S"
        )
    where = "--duration" if args.duration is not None else f"{cfg.source}: loop.duration"
    check_timed_cycles(cfg.loop.duration, cfg.loop.rate, where)
    return cfg


def _faults(specs: list[str]) -> list[Any]:
    from sim_target.faults import parse_fault

    out = []
    for text in specs:
        try:
            out.append(parse_fault(text))
        except ValueError as err:
            raise ConfigError(f"--fault {text!r}: {err}") from err
    return out


def _offline(cfg: DaemonConfig, scenario: Scenario, seed: int | None) -> dict[str, Any]:
    """``--compare``: the daemon run's controller (``[control]`` law, gains and model, not the emulated plant's
    nominal) and reference, offline on the emulated plant's scenario with the same seed."""
    from hild.model.simulate import build_controller, closed_loop

    ctrl = build_controller(cfg.control.controller, cfg.gains, cfg.model, cfg.loop.rate)
    r = closed_loop(
        scenario,
        cfg.trajectories.trajectory_named(cfg.reference.trajectory),
        ctrl,
        seed=scenario.seeds[0] if seed is None else seed,
        rate=cfg.loop.rate,
        duration=cfg.loop.duration,
        gains_name=cfg.gains.name,
    )
    return r.metrics.as_dict()


def _print(out: dict[str, Any]) -> None:
    m, lp, bus, sup = out["metrics"], out["loop"], out["bus"], out["supervisor"]
    w = sys.stdout.write
    w(
        f"hild sim: {m['scenario']} / {m['trajectory']} / {m['controller']} / gains {m['gains']}, "
        f"{m['rate']:g} Hz, {m['duration']:g} s\n"
    )
    if "mu_N" in m:
        w(
            f"  tracking   mu {m['mu_N']:.2f} N  sigma {m['sigma_N']:.2f}  max {m['max_N']:.1f}"
            f"  max>=1s {m['max_ss_N']:.1f} N  ({m['error_from']})\n"
        )
    if "mu_mm" in m:
        w(
            f"  tracking   mu {m['mu_mm']:.4f} mm  sigma {m['sigma_mm']:.4f}  E {m['E_mm']:.4f}  max {m['max_mm']:.3f}"
            f"  max>=1s {m['max_ss_mm']:.3f} mm  chatter {m['chatter']:.4f} V  ({m['error_from']})\n"
        )
    if "offline" in out:
        o = out["offline"]
        w(
            f"  offline    mu {o['mu_mm']:.4f} mm  sigma {o['sigma_mm']:.4f}  E {o['E_mm']:.4f}  max {o['max_mm']:.3f}"
            f"  max>=1s {o['max_ss_mm']:.3f} mm  (hild simulate, same controller, reference and seed)\n"
        )
    la, cp = lp["lateness_us"], lp["compute_us"]
    w(
        f"  loop       {lp['cycles']} cycles, {lp['overruns']} overruns, {lp['skipped']} skipped; lateness p50 "
        f"{la.get('p50', 0):.1f} p99 {la.get('p99', 0):.1f} p99.9 {la.get('p999', 0):.1f} "
        f"max {la.get('max', 0):.0f} us;"
        f" compute p50 {cp.get('p50', 0):.1f} p99 {cp.get('p99', 0):.1f} us ({lp['wait']}, emulator {lp['emulator']})\n"
    )
    d = bus["driver"]
    w(
        f"  bus        load {bus['load_nominal'] * 100:.1f}% (worst {bus['load_worst'] * 100:.1f}%) of "
        f"{bus['bitrate'] / 1e6:g} Mbit/s; rx {sum(d.get('rx_frames', {}).values())} tx "
        f"{sum(d.get('tx_frames', {}).values())} frames, bad {sum(d.get('rx_bad', {}).values())}\n"
    )
    if "telemetry" in out:
        w(sim_telemetry.stats_line(out["telemetry"], out["telemetry"]["rig"]))
    w(f"  supervisor {sup['final_state']} {sup['fault']} {sup['reason']}\n")
    for ev in sup["events"]:
        w(
            f"    {ev['t_s']:8.3f} s  {ev['from']} -> {ev['to']}  {ev['fault'] if ev['fault'] != 'NONE' else ''} "
            f"{ev['reason']}\n"
        )
