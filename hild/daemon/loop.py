"""The control loop: read, supervise, motion, control, shape, write, one telemetry row, on absolute deadlines.

One cycle, as plain calls on the objects that own their state::

    driver.read(now) -> Measurement (per-sensor samples) -> Station.check (the e-stop chain and guard)
      -> Supervisor.check(now, measurement) -> Motion.follow (re-arming, entry, the reference at t)
      -> controller.step(y, P_L, reference) (or Motion.force_command) -> Supervisor.shape (limits)
      -> the limit detectors -> driver.write(u, enable, rearm) -> Station.sequence (the power unit's request)
      -> heartbeat -> TelemetryRow -> ring
      -> Operator.service when something waits (events, requests, a program's segments, status)
      -> telemetry publishing, watchdog -> Ticker.wait (sleep, then spin to the next deadline)

Hot-path rules (measured in ``benchmarks/bench_daemon.py``): no logging, no growing container and no
formatting in a normal cycle; the garbage collector is frozen and disabled around the loop (``[realtime] gc``);
the rare path (:mod:`hild.daemon.operator`) runs after the cycle's command is on the bus, and only when a flag
says something waits. Every way out of :meth:`Daemon.run` (stop, fault, exception, fatal signal) commands the
valve to null with enable off first.
"""

from __future__ import annotations

import datetime
import logging
import math
import time
from collections.abc import Callable
from typing import Any

from drivers.base import IODriver
from hild.daemon.commands import Mailbox, OpState
from hild.daemon.config import DaemonConfig
from hild.daemon.detector_actions import DetectorActions
from hild.daemon.motion import Motion
from hild.daemon.operation import ProgramRun
from hild.daemon.operator import AUDITS_PER_CYCLE, Operator, ProgramChecker
from hild.daemon.ports import LockstepPlant, RunReport, RunSink, TelemetrySink
from hild.daemon.station import Station
from hild.daemon.supervisor import Fault, State, Supervisor
from hild.daemon.transducers import Transducers
from hild.host.gcpolicy import LoopGc
from hild.host.loopstats import CycleRecorder
from hild.host.runstate import RigRecords
from hild.host.sdnotify import Notifier
from hild.host.signals import FatalSignal, SignalFlags
from hild.host.timing import Ticker
from hild.model import controllers
from hild.model.trajectories import Offset, Trajectory
from hild.telemetry.ring import TelemetryRing, TelemetryRow
from hild.telemetry.schema import controller_columns

__all__ = ["AUDITS_PER_CYCLE", "Daemon", "RunReport"]

log = logging.getLogger(__name__)

NAN = math.nan
#: Null commands sent back to back on the way out (one may be lost; the amplifier applies the last).
SAFE_STOP_FRAMES = 3


def loop_controller(cfg: DaemonConfig, given: controllers.Controller | None, ts: float) -> controllers.Controller:
    """The config's controller for a loop of period ``ts`` [s], or ``given`` (which must be built for it)."""
    if given is None:
        law = cfg.control.controller
        return controllers.make(law, cfg.gains.for_controller(law), cfg.model.nominal, ts)
    if abs(given.ts - ts) > 1e-12:
        raise ValueError(f"controller built for ts = {given.ts} s, the loop's period is {ts} s")
    return given


def loop_force_controller(cfg: DaemonConfig, ts: float) -> controllers.ForceController | None:
    """The config's force law (``[control] force_controller``) for a loop of period ``ts`` [s], or None."""
    law = cfg.control.force_controller
    if not law:
        return None
    ctrl = controllers.make(law, cfg.gains.for_controller(law), cfg.model.nominal, ts)
    assert isinstance(ctrl, controllers.ForceController)
    return ctrl


def config_reference(cfg: DaemonConfig) -> Trajectory:
    """The config's reference: its force trajectory [N] (``[reference] mode = "force"``), or its position
    trajectory about ``[reference] offset``."""
    if cfg.reference.mode == "force":
        return cfg.trajectories.force_trajectory_named(cfg.reference.trajectory)
    reference = cfg.trajectories.trajectory_named(cfg.reference.trajectory)
    return Offset(reference, cfg.reference.offset) if cfg.reference.offset != 0.0 else reference


class Daemon:
    """The daemon's loop around an opened :class:`~drivers.base.IODriver` (``driver``; :meth:`run` closes it).

    It sequences hydraulic power and acts on the e-stop chain and guard (the start-up's gate,
    :func:`hild.app.startup.check_loop_acts_on`, reads the flags below). ``plant``: an emulated rig stepped in
    lock-step (``hild sim``), None on a rig; ``ring``: where rows go (a private one sized to the run by default);
    ``telemetry``: the Zenoh publisher, or None; ``clock`` [ns] and ``sleep``: injected by tests; ``wait``: the
    resolved wait strategy (``auto``: sleep+spin); ``controller``, ``reference``: replace the config's (an
    identification's safe controller and excitation; built for the loop's period); ``mailbox``: operator commands,
    one a cycle after the write; ``checker``: loads and checks programs off the loop (:class:`ProgramChecker`);
    ``armed``: a program loaded at the start (what ``start`` runs); ``stop_when_done``: end the run when a
    program has gone home (``hild sim --program``); ``today``: the calendar calibrations are due on.
    """

    SEQUENCES_HYDRAULICS = True
    ACTS_ON_INTERLOCKS = True
    #: The loop checks ``[[detectors]]`` every cycle and acts on them (hild.daemon.detector_actions).
    ACTS_ON_DETECTORS = True

    def __init__(
        self,
        cfg: DaemonConfig,
        driver: IODriver,
        *,
        plant: LockstepPlant | None = None,
        ring: TelemetryRing | None = None,
        telemetry: TelemetrySink | None = None,
        notifier: Notifier | None = None,
        clock: Callable[[], int] = time.perf_counter_ns,
        sleep: Callable[[float], None] = time.sleep,
        install_signals: bool = True,
        wait: str | None = None,
        controller: controllers.Controller | None = None,
        reference: Trajectory | None = None,
        mailbox: Mailbox | None = None,
        stop_when_done: bool = False,
        records: RigRecords | None = None,
        checker: ProgramChecker | None = None,
        armed: ProgramRun | None = None,
        today: Callable[[], datetime.date] | None = None,
    ) -> None:
        self.cfg, self.driver, self.plant, self.telemetry, self.clock = cfg, driver, plant, telemetry, clock
        self.notifier = notifier if notifier is not None else Notifier()
        lc = cfg.loop
        self.period_ns, self.period_s = lc.period_ns, lc.period_ns * 1e-9
        self.max_cycles = round(lc.duration * lc.rate) if lc.duration > 0 else 0
        capacity = self.max_cycles + 12 * int(lc.rate) + 16 if self.max_cycles else 65536
        self.recorder = CycleRecorder(capacity)
        strategy = wait or lc.wait
        self.wait_strategy = "sleep+spin" if strategy == "auto" else strategy
        margin, rec = round(lc.spin_margin * 1e9), self.recorder
        self.ticker = Ticker(
            self.period_ns, strategy=self.wait_strategy, margin_ns=margin, clock=clock, sleep=sleep, recorder=rec
        )
        self.ring = ring if ring is not None else TelemetryRing(max(capacity, cfg.telemetry.ring_cycles))
        self.controller = controller = loop_controller(cfg, controller, self.period_s)
        self._ctrl_columns, unmapped = controller_columns(controller)
        if unmapped:
            log.info("controller %s: signals %s have no telemetry column", controller.name, ", ".join(unmapped))
        self.supervisor = Supervisor(cfg.safety, self.period_s, lc.overrun_streak_trip)
        # Samples the plant cannot produce are rejected in the driver (held, counted; the supervisor trips a streak).
        driver.set_rates(cfg.rate_bounds(), self.period_s)
        #: the transducers' calibrations applied in the driver, their due dates, the load cell's zero
        self.transducers = Transducers(cfg.calibration, driver, lc.rate, today or datetime.date.today)
        self.config_reference: Trajectory = reference if reference is not None else config_reference(cfg)
        self.signals, self._install_signals, self.report = SignalFlags(), install_signals, RunReport()
        self.events: list[Any] = []  # the supervisor's events of the run, in order
        self.stop_when_done = stop_when_done
        #: program runs recorded (``[rig] runs_dir``), or None
        self.runs: RunSink | None = None
        #: the e-stop chain, guard and power unit (``[interlocks]``, ``[hydraulics]``)
        self.station = Station(cfg.hydraulics, cfg.interlocks, lc.rate, driver, self.supervisor)
        self.hydraulics = self.station.hydraulics
        self.motion = Motion(
            controller, self.supervisor, self.config_reference, period_ns=self.period_ns,
            soft=cfg.reference.soft_start, force_law=loop_force_controller(cfg, self.period_s),
            measurement=driver.measurement, armed=armed, hydraulics=self.hydraulics, inputs=self.station.input,
        )  # fmt: skip
        self.operator = Operator(self, mailbox, checker, records)
        self.motion.event = self.operator.event  # a program's progress is told where every event goes
        #: the ``[[detectors]]`` checked each cycle, or None (then the loop tests this attribute and nothing else)
        self.detectors: DetectorActions | None = DetectorActions(self) if cfg.detectors else None

    def op_state(self) -> OpState:
        return self.operator.op_state()

    # -- the run ---------------------------------------------------------------------------------------------
    def run(self) -> RunReport:
        """Run until stopped (signal, ``loop.duration``, or :meth:`request_stop`); returns the report."""
        opened = clean = False
        try:
            if self._install_signals:  # in the try: a fatal signal that lands while they go in gets the safe stop
                self.signals.install()
            self.operator.open_records()  # refused (it raises): the valve null all the same, nothing else sent
            opened = True
            with LoopGc(self.cfg.realtime.gc if self.cfg.realtime.gc != "freeze" else "freeze+disable"):
                self.notifier.ready(f"rig {self.cfg.rig.name}: control loop at {self.cfg.loop.rate:g} Hz")
                self._loop()
            self.signals.hold()  # in the try (and the except): a signal landing as it is taken still gets the safe stop
            clean = True
        except BaseException as err:  # a fatal signal, or an exception (latched as a fault), once running
            self.signals.hold()
            if opened:
                if not isinstance(err, FatalSignal):
                    self.supervisor.trip(Fault.EXCEPTION, f"{type(err).__name__}: {err}", self.clock())
                self.report.ended_by(err)
            raise
        finally:
            self._safe_stop()
            self.operator.end_records(clean)  # clean: a stop, SIGTERM/SIGINT, the duration (not the watchdog's abort)
            if self._install_signals:
                self.signals.restore()
        if self.signals.pending and not self.report.exit_code:  # it came during the safe stop, which went on
            self.report.exit_code = 128 + self.signals.pending
        return self.report

    def request_stop(self) -> None:
        self.signals.stop = True

    def _loop(self) -> None:
        drv, sup, ctrl, ticker, clock, ring, plant = (
            self.driver, self.supervisor, self.controller, self.ticker, self.clock, self.ring, self.plant
        )
        tel, flags, notifier, motion, op = self.telemetry, self.signals, self.notifier, self.motion, self.operator
        record_work, period, bounded = self.recorder.record_work, self.period_ns, self.max_cycles or self.stop_when_done
        follow, release, service = motion.follow, motion.release, op.service
        waiting, audits, status_every, cal = op.waiting, op.audits, op._status_every, self.transducers
        # the driver updates these samples in place on every read (the load cell's NaN until its first frame)
        pos, pres, frc = drv.measurement.position, drv.measurement.pressure, drv.measurement.force
        station, row, ctrl_columns, stale_ns = self.station, TelemetryRow(), self._ctrl_columns, sup.stale_ns
        watched, sequenced, active, stopped = station.watched, station.sequenced, State.ACTIVE, State.STOPPED
        e2e_total = stale_total = n = 0
        ticker.start()
        while True:
            tick = ticker.wait()
            now = tick.scheduled_ns
            if flags.stop or flags.reset:  # rare: a signal or request_stop
                op.signalled(n, now)
            p0 = clock()
            if plant is not None:
                plant.step(now)
            c0 = clock()
            m = drv.read(c0)  # read
            y = pos.y
            p1 = pres.p1
            p2 = pres.p2
            e2e_total += m.bad
            if pos.age_ns > stale_ns or pres.age_ns > stale_ns:
                stale_total += 1
            if watched:  # the e-stop chain acts in this cycle: a trip nulls the valve before the write
                station.check(n, c0)
            u = 0.0
            enable = rearm = False
            yd = yd1 = fd_row = NAN
            if sup.check(c0, m, ticker.overrun_streak):  # supervise
                p_l = p1 - p2
                r = follow(n, now, y, p_l, tick.skipped)  # motion
                if r is None:
                    rearm = True
                elif motion.force:  # force control: the reference in N, the load cell the feedback
                    fd_row = r[0]
                    u = motion.force_command(y, p_l, r, c0)  # control, shape
                    enable = sup.state is active
                else:
                    yd, yd1, yd2, yd3 = r
                    u_req = ctrl.step(y, p_l, yd, yd1, yd2, yd3)  # control
                    u = sup.shape(u_req, y, yd, c0)  # shape
                    if u != u_req:
                        ctrl.applied(u)
                    enable = sup.state is active
            else:
                release()
            det = self.detectors  # [[detectors]] (hild.daemon.detector_actions): shaped, not yet written, any state
            if det is not None and det.cycle(n, y, p1, p2, yd, u, c0):  # an interlock: the valve null this cycle
                u = 0.0
                enable = rearm = False
            sup.sent(drv.write(u, enable, rearm, now_ns=c0), c0)  # write
            if sequenced:  # the power unit's sequence, on the loop closed or not this cycle
                station.sequence(n, c0, motion.controlling)
            state = sup.state
            drv.heartbeat(state, sup.fault, None, c0)  # IntEnums: int() of them costs ~70 ns each
            c1 = clock()
            row.cycle = n  # row
            row.t = (now - ticker.origin_ns) * 1e-9
            row.yd = yd
            row.yd1 = yd1
            row.y = y
            row.p1 = p1
            row.p2 = p2
            row.u = u
            row.enable = enable
            row.controller = ctrl_columns()
            row.lateness_us = tick.lateness_ns * 1e-3
            row.compute_us = (c1 - c0) * 1e-3
            row.state = state
            row.fault = sup.fault
            row.overruns = ticker.overruns
            row.e2e_errors = e2e_total
            row.stale = stale_total
            row.truth_y = plant.truth.y if plant is not None else NAN
            row.force = frc.f
            row.fd = fd_row
            row.segment = motion.segment  # the test's counters, as Motion.follow counted them
            row.cycle_count = motion.cycle_count
            ring.write(row)
            record_work(c1 - c0, c0 - p0)
            n += 1
            if (
                sup.events or motion.due or op.reset_ignored or waiting or audits or station.changed
                or cal.zeroing or n % status_every == 0
            ):  # fmt: skip
                service(n, now, y)  # the rare path, after the command is on the bus
            if tel is not None:
                tel.service(ticker.next_deadline_ns)
            if tick.lateness_ns < period and notifier.watchdog_if_due(c0):
                self.report.watchdog_pets += 1
            if state is stopped:
                break
            if bounded:
                op.bounds(n)
        self.report.active_from_cycle = motion.active_from
        self.cycles_run = n

    def _safe_stop(self) -> None:
        """Null command with enable off, heartbeat STOPPED, then close: on every way out."""
        self.signals.hold()  # a signal from here on must not cut this short
        sup = self.supervisor
        now = self.clock()
        try:
            for _ in range(SAFE_STOP_FRAMES):
                self.driver.write(0.0, False, False, now_ns=now)
        except Exception:
            log.exception("null command on the way out failed")
        sup.stop(self.report.stop_cause or "stopped", now)
        try:
            self.driver.heartbeat(int(sup.state), int(sup.fault), None, now)
        except Exception:
            log.exception("last heartbeat failed")
        self.ticker.stop()
        self.driver.close()  # sends the null command once more, last
        self.notifier.stopping(f"stopped: {sup.state.name} {sup.fault.name} {sup.reason}".strip())
        if self.supervisor.events:
            self.operator.take_events()
        self.operator.answer_waiting()
        self.report.fill(self.ticker, self.recorder, sup, self.events, self.plant is not None)
        if self.telemetry is not None:
            try:
                self.telemetry.close()
            except Exception:
                log.exception("closing telemetry failed")
