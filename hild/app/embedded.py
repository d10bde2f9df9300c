"""The daemon against the embedded emulator, and hild sim's summary of the run (``hild sim``, ``hild excite
--sim``, the benchmarks)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.busload import cyclic_load
from hild.app.rig import EmbeddedRig
from hild.app.startup import RunResult, open_daemon
from hild.daemon.config import DaemonConfig
from hild.daemon.runmetrics import run_metrics
from hild.model.scenario import FaultSpec, Scenario

if TYPE_CHECKING:
    from hild.daemon.operation import ProgramRun
    from hild.model.controllers import Controller
    from hild.model.trajectories import Trajectory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimRun(RunResult):
    """A run against the embedded emulator: the :class:`RunResult` and ``hild sim``'s summary of it (metrics,
    loop, bus, supervisor, telemetry), as its ``--json`` writes it."""

    summary: dict[str, object] = field(default_factory=dict)


def simulate_in_loop(
    cfg: DaemonConfig,
    scenario: Scenario,
    *,
    faults: list[FaultSpec] | None = None,
    seed: int | None = None,
    can_log: Path | None = None,
    telemetry: bool = False,
    controller: Controller | None = None,
    reference: Trajectory | None = None,
    wait_subscriber_s: float = 0.0,
    clock: Callable[[], int] | None = None,
    sleep: Callable[[float], None] | None = None,
    program: ProgramRun | None = None,
    ctl_socket: Path | None = None,
    runs_dir: Path | None = None,
) -> SimRun:
    """Run the daemon against the embedded emulator (:func:`hild.app.startup.open_daemon` with an
    :class:`EmbeddedRig`). ``controller`` and ``reference`` replace the config's. With ``telemetry`` the run
    publishes (``HildError`` if the Zenoh session cannot be opened), after waiting up to ``wait_subscriber_s``
    for a subscriber. ``clock`` and ``sleep`` replace the loop's (a fake clock runs the lock-step loop as fast as
    it computes; the ``can_log`` timestamps then come from that clock too). ``program``: a checked program
    started at the first READY (the run ends when it is home, unless ``ctl_socket`` serves operator commands).
    ``runs_dir``: record every program run there (default: the config's ``[rig] runs_dir``)."""
    rig = EmbeddedRig(scenario, tuple(faults or ()), seed, can_log)
    with open_daemon(
        cfg,
        rig=rig,
        controller=controller,
        reference=reference,
        telemetry=telemetry,
        wait_subscriber_s=wait_subscriber_s,
        clock=clock,
        sleep=sleep,
        program=program,
        stop_when_done=program is not None and ctl_socket is None,
        ctl_socket=ctl_socket,
        runs_dir=runs_dir,
    ) as session:
        result = session.run()
    values = {f.name: getattr(result, f.name) for f in fields(RunResult)}
    return SimRun(**values, summary=summary(cfg, result))


def summary(cfg: DaemonConfig, result: RunResult) -> dict[str, object]:
    """``hild sim``'s report of a run: tracking metrics, loop timing, bus and supervisor figures."""
    from drivers.codec import Protocol

    report = result.report
    metrics = run_metrics(cfg, result.rows, report, scenario=cfg.sim.scenario)
    load = cyclic_load(Protocol.load(cfg.can.dbc), cfg.can.bitrate, loop_hz=cfg.loop.rate)
    bus = {
        "bitrate": cfg.can.bitrate,
        "load_nominal": load.nominal,
        "load_worst": load.worst,
        "driver": result.bus,
        "emulator": result.emulator,
        "frames_logged": result.frames_logged,
    }
    loop = {
        "rate_hz": cfg.loop.rate,
        "wait": result.wait,
        "emulator": "lockstep" if result.lockstep else "thread",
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
    out: dict[str, Any] = {"metrics": metrics, "loop": loop, "bus": bus, "supervisor": sup}
    if result.telemetry is not None:
        out["telemetry"] = result.telemetry
    return out
