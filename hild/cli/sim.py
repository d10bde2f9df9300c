"""``hild sim``: the daemon with the plant emulator embedded on the in-process virtual CAN bus.

Every frame is still encoded, sent, received and decoded. The emulator runs in lock-step by default: the loop
steps it once per cycle before draining its driver (one Python thread; an emulator thread would share the GIL
with the loop and cost it its deadlines: see ``benchmarks/bench_embedded.py``), or ``--emulator thread``.
No root, no kernel CAN, no network.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.busload import cyclic_load
from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from hild import runtime
from hild.cli import sim_telemetry
from hild.cli.common import positive_float
from hild.config import DaemonConfig, load_config
from hild.controllers import NAMES
from hild.daemon import Daemon, RunReport
from hild.errors import ConfigError, HildError
from hild.metrics import compute, hf_cutoff
from hild.scenario import load_scenario

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "sim",
        help="the daemon against the embedded plant emulator (no hardware)",
        description="Run the real daemon loop against the plant emulator on python-can's in-process "
        "virtual bus, and report tracking, loop timing and bus figures.",
    )
    p.add_argument("--config", default="sim", metavar="PATH", help="daemon config (default: the shipped sim.toml)")
    p.add_argument(
        "--scenario",
        default="realistic",
        metavar="NAME|PATH",
        help="scenario: the emulated plant, the controller's nominal model and the trajectories",
    )
    p.add_argument("--trajectory", default="sine", metavar="NAME")
    p.add_argument("--controller", default="eso-bsmc", choices=NAMES)
    p.add_argument("--gains", default="tuned", metavar="tuned|paper|PATH")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="seconds of control")
    p.add_argument("--rate", type=positive_float, default=None, metavar="HZ", help="loop rate")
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
    p.add_argument("--seed", type=int, default=None, help="noise seed of the emulator")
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
        help="write time, command, position, P1, P2 of the controlled part of the run: a recording "
        "`hild identify` reads",
    )
    p.add_argument("--telemetry", action="store_true", help="publish telemetry to Zenoh (loopback) while running")
    sim_telemetry.add_options(p)
    p.add_argument(
        "--compare", action="store_true", help="also run `hild simulate` on the same scenario and seed and print both"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    scenario = load_scenario(cfg.sim.scenario)
    faults = _faults(args.fault)
    report, out = simulate_in_loop(
        cfg,
        scenario,
        faults=faults,
        seed=args.seed,
        can_log=args.can_log,
        telemetry=args.telemetry,
        wait_subscriber_s=args.wait_subscriber,
    )
    rows = out.pop("_rows")
    for key in [k for k in out if k.startswith("_")]:
        del out[key]
    if args.compare:
        out["offline"] = _offline(cfg, scenario, args.seed)
    _print(out)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    if args.record is not None:
        from hild.telemetry.ingest import write_rrd

        write_rrd(args.record, rows, rig=cfg.rig.name)
        print(f"wrote {args.record}", file=sys.stderr)
    if args.recording is not None:
        from hild.ident.recording import Recording

        win = control_window(rows, report, cfg.loop.rate, cfg.loop.duration)
        Recording.from_rows(win, source=f"hild sim {cfg.sim.scenario}", meta={"rig": cfg.rig.name}).write(
            args.recording
        )
        print(f"wrote {args.recording}", file=sys.stderr)
    return report.exit_code


def config_from_args(args: argparse.Namespace) -> DaemonConfig:
    """The daemon config of a ``hild sim`` run: the config file with the options applied, all checked first."""
    if args.can_log is not None and args.can_log.suffix not in (".log", ".asc", ".blf", ".csv", ".trc"):
        raise ConfigError(f"--can-log {args.can_log}: use a .log path (candump format)")
    if args.record is not None and args.record.suffix != ".rrd":
        raise ConfigError(f"--record {args.record}: expected a .rrd path")
    overrides: dict[str, dict[str, Any]] = {
        "control": {"controller": args.controller, "gains": args.gains, "model": args.scenario},
        "reference": {"scenario": args.scenario, "trajectory": args.trajectory},
        "sim": {"scenario": args.scenario},
        "can": {"interface": "virtual", "channel": f"hild-sim-{os.getpid()}"},
    }
    if args.duration is not None:
        overrides["loop"] = {"duration": args.duration}
    if args.rate is not None:
        overrides.setdefault("loop", {})["rate"] = args.rate
    if args.emulator is not None:
        overrides["sim"]["emulator"] = args.emulator
    sim_telemetry.check_options(args)
    for section, values in sim_telemetry.overrides(args).items():
        overrides.setdefault(section, {}).update(values)
    cfg = load_config(args.config, overrides)
    if cfg.loop.duration <= 0:
        raise ConfigError(f"{cfg.source}: hild sim needs loop.duration > 0 (or --duration)")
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


def simulate_in_loop(
    cfg: DaemonConfig,
    scenario: Any,
    *,
    faults: list[Any] | None = None,
    seed: int | None = None,
    can_log: Path | None = None,
    telemetry: bool = False,
    controller: Any = None,
    reference: Any = None,
    wait_subscriber_s: float = 0.0,
    clock: Callable[[], int] | None = None,
    sleep: Callable[[float], None] | None = None,
) -> tuple[RunReport, dict[str, Any]]:
    """Run the daemon against the embedded emulator; returns the report and the summary dict (whose ``_rows``
    holds every telemetry row of the run). ``controller`` and ``reference`` replace the config's. With
    ``telemetry`` the run publishes (``HildError`` if the Zenoh session cannot be opened), after waiting up to
    ``wait_subscriber_s`` for a subscriber. ``clock`` and ``sleep`` replace the loop's (a fake clock runs the
    lock-step loop as fast as it computes; the ``can_log`` timestamps then come from that clock too)."""
    from sim_target.emulator import Emulator
    from sim_target.runner import EmulatorThread

    protocol = Protocol.load(cfg.can.dbc)
    emu_bus = can.Bus(interface="virtual", channel=cfg.can.channel, ignore_config=True, rx_queue_size=4096)
    tap = None
    if can_log is not None:
        tap = FrameTap(now=time.time if clock is None else lambda: clock() * 1e-9)
    if faults:
        scenario = scenario.with_overrides(faults=tuple(scenario.faults) + tuple(faults))
    em = scenario.emulator
    if min(em.position_rate, em.pressure_rate) < cfg.loop.rate:
        # The embedded rig samples at least as fast as the loop runs (at 2 kHz, 1 kHz sensors would feed every
        # other cycle a stale sample); a rig's own sensor rates are what its scenario says.
        log.info("emulated sensors raised to the loop's %g Hz", cfg.loop.rate)
        scenario = scenario.with_overrides(
            emulator=dataclasses.replace(
                em,
                position_rate=max(em.position_rate, cfg.loop.rate),
                pressure_rate=max(em.pressure_rate, cfg.loop.rate),
                integration_rate=max(em.integration_rate, 2 * cfg.loop.rate),
            )
        )
    if cfg.sim.amp_watchdog > 0:
        scenario = scenario.with_overrides(
            emulator=dataclasses.replace(scenario.emulator, watchdog=cfg.sim.amp_watchdog)
        )
    emulator = Emulator(scenario, emu_bus, protocol, seed=seed)
    host = runtime.host_report()
    driver = CanDriver(cfg.can, protocol, bus_factory=tap.factory(can.Bus) if tap is not None else can.Bus)
    if tap is not None:
        tap.attach(emu_bus, rx=True)
    driver.open()
    thread = None
    publisher = None
    setup = None
    try:
        setup = runtime.realtime(cfg)
        lockstep = cfg.sim.emulator == "lockstep"
        daemon = Daemon(
            cfg,
            driver,
            plant=emulator if lockstep else None,
            wait=runtime.wait_strategy(cfg, setup),
            controller=controller,
            reference=reference,
            clock=clock or time.perf_counter_ns,
            sleep=sleep or time.sleep,
        )
        if telemetry:
            publisher = _open_telemetry(cfg, daemon, runtime.summary(cfg, host, setup), wait_subscriber_s)
        if not lockstep:
            thread = EmulatorThread(emulator)
            thread.start()
        report = daemon.run()
    finally:
        runtime.undo_realtime(setup)
        if thread is not None:
            thread.stop()
        emu_bus.shutdown()
    frames_logged = tap.write(can_log, cfg.can.channel) if tap is not None and can_log is not None else 0
    rows = _rows(daemon)
    out = _summary(cfg, daemon, report, rows, emulator, protocol, lockstep)
    out["bus"]["frames_logged"] = frames_logged
    if publisher is not None:
        out["telemetry"] = {"rig": cfg.rig.name, **publisher.stats()}
    out["_rows"] = rows
    out["_lateness_ns"] = daemon.recorder.lateness()
    out["_compute_ns"] = list(daemon._compute[: min(daemon.cycles_run, len(daemon._compute))])
    return report, out


def _open_telemetry(cfg: DaemonConfig, daemon: Daemon, info: dict[str, Any], wait_s: float) -> Any:
    """The daemon's publisher, after waiting up to ``wait_s`` for a subscriber; ``HildError`` (driver closed)
    when it cannot be opened, since the run was asked to publish."""
    from hild.cli.run import open_telemetry

    publisher = open_telemetry(cfg, daemon, info)
    if publisher is None:
        daemon.driver.close()
        raise HildError(
            f"--telemetry: no Zenoh session for rig {cfg.rig.name!r} on listen {list(cfg.telemetry.listen)} "
            f"connect {list(cfg.telemetry.connect)} (see the error above; another rig on the same port? "
            "give each its own --zenoh-listen)"
        )
    if wait_s > 0:
        sim_telemetry.wait_for_subscriber(publisher, wait_s)
    daemon.telemetry = publisher
    return publisher


def _rows(daemon: Daemon) -> np.ndarray:
    from hild.telemetry.schema import rows_to_array

    _, data, _ = daemon.ring.reader(from_start=True).take()
    return rows_to_array(data)


def control_window(rows: np.ndarray, report: RunReport, rate: float, duration: float) -> np.ndarray:
    """The rows of the controlled part of a run: from the first cycle with a reference, ``duration`` long."""
    if report.active_from_cycle < 0:
        return rows[:0]
    start = report.active_from_cycle
    sel = rows[(rows["cycle"] >= start) & np.isfinite(rows["yd"])]
    return sel[: round(duration * rate) + 1]


def _summary(
    cfg: DaemonConfig,
    daemon: Daemon,
    report: RunReport,
    rows: np.ndarray,
    emulator: Any,
    protocol: Protocol,
    lockstep: bool,
) -> dict[str, Any]:
    win = control_window(rows, report, cfg.loop.rate, cfg.loop.duration)
    metrics: dict[str, Any] = {
        "scenario": cfg.sim.scenario,
        "trajectory": cfg.reference.trajectory,
        "controller": cfg.control.controller,
        "gains": cfg.gains.name,
        "rate": cfg.loop.rate,
        "duration": cfg.loop.duration,
        "rows": int(win.size),
    }
    if win.size > 10:
        truth = win["truth_y"].astype(float)
        use_truth = bool(np.isfinite(truth).all())
        y = truth if use_truth else win["y"].astype(float)
        t = win["t"] - win["t"][0]
        traj = cfg.trajectories.trajectory_named(cfg.reference.trajectory)
        m = compute(
            t,
            y - win["yd"].astype(float),
            win["u"].astype(float),
            cfg.gains.for_controller(cfg.control.controller).u_max,
            hf_cutoff(traj.top_frequency),
        )
        metrics.update(m.as_dict())
        metrics["error_from"] = "emulator truth" if use_truth else "measured position (includes sensor noise)"
    stats = daemon.driver.stats
    load = cyclic_load(protocol, cfg.can.bitrate, loop_hz=cfg.loop.rate)
    bus = {
        "bitrate": cfg.can.bitrate,
        "load_nominal": load.nominal,
        "load_worst": load.worst,
        "driver": stats.as_dict(),
        "emulator": emulator.summary(),
    }
    loop = {
        "rate_hz": cfg.loop.rate,
        "wait": daemon.wait_strategy,
        "emulator": "lockstep" if lockstep else "thread",
        "cycles": report.cycles,
        "overruns": report.overruns,
        "skipped": report.skipped,
        "max_overrun_streak": report.max_overrun_streak,
        "lateness_us": report.lateness_us,
        "compute_us": report.compute_us,
        "emulator_step_us": report.plant_step_us,
    }
    sup = {
        "final_state": report.final_state,
        "fault": report.fault,
        "reason": report.reason,
        "events": report.events,
        "stop_cause": report.stop_cause,
    }
    return {"metrics": metrics, "loop": loop, "bus": bus, "supervisor": sup}


def _offline(cfg: DaemonConfig, scenario: Any, seed: int | None) -> dict[str, Any]:
    from hild.simulate import build_controller, closed_loop

    ctrl = build_controller(cfg.control.controller, cfg.gains, scenario, cfg.loop.rate)
    r = closed_loop(
        scenario,
        cfg.reference.trajectory,
        ctrl,
        seed=scenario.seeds[0] if seed is None else seed,
        rate=cfg.loop.rate,
        duration=cfg.loop.duration,
        gains_name=cfg.gains.name,
    )
    return r.metrics.as_dict()


class FrameTap:
    """Records every frame the two nodes of the embedded bus send, for ``--can-log``.

    A third virtual bus listening would cost the loop a deep copy of every frame and a growing queue of
    messages (measured: 3-5x the overruns); this keeps (time, id, flags, data) per send instead, and builds the
    messages for the log writer after the run.
    """

    def __init__(self, now: Callable[[], float] = time.time) -> None:
        self.frames: list[tuple[float, int, bool, bool, bytes, bool]] = []
        self._now = now

    def attach(self, bus: can.BusABC, rx: bool) -> can.BusABC:
        """Record what ``bus`` sends; ``rx``: the frames are received ones from the daemon's point of view."""
        send = bus.send
        frames = self.frames
        now = self._now

        def tapped(msg: can.Message, timeout: float | None = None) -> None:
            send(msg, timeout)  # raises when the frame was not sent: then it is not logged either
            frames.append((now(), msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, bytes(msg.data), rx))

        bus.send = tapped  # type: ignore[method-assign]
        return bus

    def factory(self, make: Any) -> Any:
        def bus_factory(**kwargs: Any) -> can.BusABC:
            return self.attach(make(**kwargs), rx=False)

        return bus_factory

    def write(self, path: Path, channel: str) -> int:
        """Write the frames in candump's log format (or by ``path``'s suffix, as python-can's Logger does)."""
        with can.Logger(str(path)) as writer:
            for ts, fid, ext, err, data, rx in self.frames:
                writer.on_message_received(
                    can.Message(
                        timestamp=ts,
                        arbitration_id=fid,
                        is_extended_id=ext,
                        is_error_frame=err,
                        data=data,
                        channel=channel,
                        is_rx=rx,
                    )
                )
        return len(self.frames)


def _print(out: dict[str, Any]) -> None:
    m, lp, bus, sup = out["metrics"], out["loop"], out["bus"], out["supervisor"]
    w = sys.stdout.write
    w(
        f"hild sim: {m['scenario']} / {m['trajectory']} / {m['controller']} / gains {m['gains']}, "
        f"{m['rate']:g} Hz, {m['duration']:g} s\n"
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
            f"  max>=1s {o['max_ss_mm']:.3f} mm  (hild simulate, same scenario and seed)\n"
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
