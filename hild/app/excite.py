"""Identification runs through the daemon: an excitation plan checked against the daemon's own limits, armed as
its controller and reference, played against the embedded emulator or on the configured bus, and recorded from
the daemon's telemetry rows (what was sent and measured, never the emulator's truth)::

    run = plan_for_daemon(load_excite("excite"), load_config("rig"))   # ExcitationError before any bus
    result = excite_on_bus(run)                                         # or excite_in_loop(run, scenario)
    result.recording().write("run.parquet")

Closed loop, the reference is the profile behind a lead-in as long as the daemon's ``[reference] soft_start``
(:class:`~hild.commission.openloop.LeadIn`): the soft start brings the axis from where it rests to the profile's
start, then the profile plays as planned; the recording is the profile's part. Open loop, the controller is an
:class:`~hild.commission.openloop.OpenLoopController` and the reference a hold at the start position.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hild.commission.config import ExciteConfig
from hild.commission.excitation import ExcitationProfile, OpenLoopCommand
from hild.commission.grid import on_grid
from hild.commission.openloop import LeadIn, OpenLoopController
from hild.commission.plan import ExcitationPlan, plan_excitation
from hild.commission.recording import Recording
from hild.commission.safety import (
    check_following_error,
    closed_loop_following_error,
    daemon_limits,
    open_loop_excursion,
)
from hild.daemon.config import DaemonConfig
from hild.daemon.loop import RunReport
from hild.errors import RecordingError
from hild.model.controllers.base import Controller
from hild.model.plant import LoadProfile
from hild.model.scenario import Scenario
from hild.model.trajectories import Trajectory

if TYPE_CHECKING:
    from drivers.base import IODriver
    from hild.daemon.ports import LockstepPlant

log = logging.getLogger(__name__)


class SimulatedClock:
    """A monotonic clock [ns] for the lock-step simulation that moves only when read (by ``read_cost_ns``) or
    slept on: the loop runs as fast as it computes, every deadline met, its schedule that of the real clock.
    ``clock`` and ``sleep`` of :func:`excite_in_loop` (``hild excite --sim --fast``)."""

    def __init__(self, start_ns: int = 10**12, read_cost_ns: int = 2_000) -> None:
        self.now = start_ns
        self.read_cost_ns = read_cost_ns

    def __call__(self) -> int:
        self.now += self.read_cost_ns
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += round(seconds * 1e9)


@dataclass(frozen=True)
class DaemonExcitation:
    """A plan checked against a daemon config, and that config set up to play it.

    ``cfg`` is the daemon config with ``loop.duration = lead + plan.duration`` and autostart on (the command
    that starts the run is the start request). ``following_error`` is the predicted peak |y - y_d| [m] (open
    loop: the excursion from ``start_position``).
    """

    plan: ExcitationPlan
    cfg: DaemonConfig
    lead: float
    following_error: float
    start_position: float

    @property
    def rate(self) -> float:
        return self.cfg.loop.rate

    def controller(self) -> Controller:
        """A fresh controller for one run: the plan's safe controller, or the open-loop command."""
        nominal = self.cfg.model.nominal
        if isinstance(self.plan.excitation, OpenLoopCommand):
            return OpenLoopController(self.plan.excitation, nominal, 1.0 / self.rate, self.cfg.safety.command_limit)
        return self.plan.controller(nominal, self.rate)

    def reference(self, controller: Controller) -> Trajectory:
        if isinstance(controller, OpenLoopController):
            return controller.reference
        assert isinstance(self.plan.excitation, ExcitationProfile)
        return LeadIn(self.plan.excitation, self.lead)


def plan_for_daemon(
    excite: ExciteConfig,
    cfg: DaemonConfig,
    *,
    open_loop: bool = False,
    amplitude_v: float | None = None,
    start_position: float | None = None,
) -> DaemonExcitation:
    """Plan ``excite`` on the daemon's nominal model and rate, checked against its ``[safety]`` (and the
    excitation's ``[limits]``), following error included; raises ExcitationError / ConfigError naming the key.

    ``start_position`` [m]: where the axis rests when an open-loop run starts (default ``excite.offset``).
    """
    nominal, rate = cfg.model.nominal, cfg.loop.rate
    limits = daemon_limits(cfg.safety, nominal, excite.limits, cfg.source)
    y0 = float(excite.values["offset"] if start_position is None else start_position)
    # the config's model scenario's specimen, if it has one: its force is in the predicted pressure and command
    plan = plan_excitation(
        excite,
        nominal,
        rate,
        limits=limits,
        open_loop=open_loop,
        amplitude_v=amplitude_v,
        y0=y0,
        specimen=cfg.model.specimen,
    )
    if isinstance(plan.excitation, ExcitationProfile):
        peak, t_peak = closed_loop_following_error(plan.excitation, plan.controller(nominal, rate), nominal, rate)
        at = f"at t = {t_peak:.2f} s "
    else:
        peak, at = open_loop_excursion(plan.prediction, y0), ""
    check_following_error(
        peak, at, limits.margin, cfg.safety, plan.description, cfg.source, open_loop=not plan.closed_loop
    )
    lead = cfg.reference.soft_start if plan.closed_loop else 0.0
    # The command is the operator's start (docs/commissioning.md): the run starts itself, on a rig too, and stops
    # after the profile. Both sections are validated again, not copied past their fields' bounds.
    armed = dataclasses.replace(  # the excitation's duration is bounded well inside [loop] duration's year
        cfg,
        loop=type(cfg.loop).model_validate({**cfg.loop.model_dump(), "duration": lead + plan.duration}),
        reference=type(cfg.reference).model_validate({**cfg.reference.model_dump(), "autostart": True}),
    )
    return DaemonExcitation(plan, armed, lead, peak, y0)


@dataclass
class ExciteResult:
    """What a run through the daemon gave: its report, every telemetry row, the summary of ``hild sim``."""

    run: DaemonExcitation
    report: RunReport
    rows: np.ndarray
    summary: dict[str, object] = field(default_factory=dict)
    meta: dict[str, str] = field(default_factory=dict)

    def recording(self, source: str = "") -> Recording:
        """The excitation's part of the run; RecordingError if the run did not complete it."""
        rep = self.report
        if rep.fault != "NONE":
            raise RecordingError(f"the run tripped the supervisor: {rep.fault}: {rep.reason}; nothing recorded")
        return recording_from_rows(
            self.rows, rep, self.run.rate, self.run.lead, self.run.plan.duration, source, self.meta
        )


def recording_from_rows(
    rows: np.ndarray,
    report: RunReport,
    rate: float,
    lead: float,
    duration: float,
    source: str = "",
    meta: dict[str, str] | None = None,
) -> Recording:
    """The rows of the first controlled stretch of a run from ``lead`` s on: ``duration * rate`` samples on the
    loop's grid (skipped cycles are holes, filled up to :data:`hild.commission.grid.MAX_FILL`), time from 0 at the
    first."""
    if report.active_from_cycle < 0:
        raise RecordingError(f"the daemon never started control ({report.stop_cause or report.reason})")
    rows = rows[rows["cycle"] >= report.active_from_cycle]
    controlled = np.isfinite(rows["yd"])
    end = int(np.argmin(controlled)) if not controlled.all() else rows.size
    rows = rows[:end]
    t = rows["t"].astype(float)
    k = np.rint((t - t[0]) * rate).astype(np.int64)
    first, last = round(lead * rate), round((lead + duration) * rate)
    got = float(k[-1]) / rate if k.size else 0.0
    if k.size == 0 or k[-1] < last - 1:
        raise RecordingError(
            f"the run ended after {got:.3f} s of control, before the excitation's end at {lead + duration:g} s "
            f"({report.stop_cause or report.reason or 'stopped'})"
        )
    sel = k >= first
    names = ["u", "y", "p1", "p2", "yd"]
    # the load cell's force, on a rig that has one (NaN throughout without one: then no force column)
    with_force = "force" in (rows.dtype.names or ()) and bool(np.isfinite(rows["force"][sel]).any())
    if with_force:
        names.append("force")
    cols = np.column_stack([rows[c][sel].astype(float) for c in names])
    grid, filled = on_grid(k[sel] - first, cols, last - first)
    info = {
        "rate_loop_Hz": f"{rate:g}",
        "lead_in_s": f"{lead:g}",
        "loop_t0_s": f"{t[0] + lead:.9g}",
        "cycles_filled": str(filled),
        "overruns": str(report.overruns),
        **(meta or {}),
    }
    tt = np.arange(grid.shape[0]) / rate
    force = grid[:, 5] if with_force else None
    return Recording(tt, grid[:, 0], grid[:, 1], grid[:, 2], grid[:, 3], grid[:, 4], source, info, f=force)


def _meta(run: DaemonExcitation, **extra: str) -> dict[str, str]:
    ctrl = run.plan.controller_name if run.plan.closed_loop else "open-loop"
    return {
        "mode": "closed-loop" if run.plan.closed_loop else "open-loop",
        "controller": ctrl,
        "excitation": run.plan.description,
        "rig": run.cfg.rig.name,
        "daemon_config": run.cfg.source,
        **extra,
    }


def excite_in_loop(
    run: DaemonExcitation,
    scenario: Scenario,
    *,
    seed: int = 1,
    with_load: bool = False,
    can_log: Path | None = None,
    telemetry: bool = False,
    clock: Callable[[], int] | None = None,
    sleep: Callable[[float], None] | None = None,
) -> ExciteResult:
    """Play ``run`` through the daemon against the embedded emulator of ``scenario`` (``hild sim``'s path:
    lock-step, every frame over the virtual bus). The scenario's load acts only if ``with_load`` (an
    unmeasured load biases identification)."""
    from hild.app.embedded import simulate_in_loop

    sc = scenario if with_load else scenario.with_overrides(load=LoadProfile(0.0, 0.0, ()))
    ctrl = run.controller()
    sim = simulate_in_loop(
        run.cfg,
        sc,
        seed=seed,
        can_log=can_log,
        telemetry=telemetry,
        controller=ctrl,
        reference=run.reference(ctrl),
        clock=clock,
        sleep=sleep,
    )
    meta = _meta(run, scenario=scenario.name, seed=str(seed), load="scenario" if with_load else "none")
    return ExciteResult(run, sim.report, sim.rows, sim.summary, meta)


def excite_on_bus(
    run: DaemonExcitation,
    *,
    driver: IODriver | None = None,
    plant: LockstepPlant | None = None,
    clock: Callable[[], int] = time.perf_counter_ns,
    sleep: Callable[[float], None] = time.sleep,
    install_signals: bool = True,
) -> ExciteResult:
    """Play ``run`` through the daemon on the configured bus, as ``hild run`` does (real-time set-up, telemetry
    if the config enables it). ``driver``: an opened driver (default: the config's, opened here); ``plant``: an
    emulated rig stepped by the loop (lock-step tests), None on a rig."""
    from hild.app.startup import open_daemon

    cfg = run.cfg
    ctrl = run.controller()
    with open_daemon(
        cfg,
        driver=driver,
        plant=plant,
        controller=ctrl,
        reference=run.reference(ctrl),
        clock=clock,
        sleep=sleep,
        install_signals=install_signals,
    ) as session:
        result = session.run()
    return ExciteResult(run, result.report, result.rows, {}, _meta(run, bus=f"{cfg.can.interface}:{cfg.can.channel}"))
