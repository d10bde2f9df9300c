"""The control loop: read, supervise, control, command, one telemetry row, on absolute deadlines.

One cycle, as data::

    driver.read(now) -> Measurement (per-sensor samples) -> Supervisor.check(now, measurement)
      -> controller.step(y, P_L, reference(t)) -> Supervisor.shape (limits) -> driver.write(u, enable, rearm)
      -> heartbeat -> TelemetryRow (the controller's declared signals in its columns) -> ring
      -> (events, telemetry publishing, watchdog) -> Ticker.wait (sleep, then spin to the next deadline)

Hot-path rules (measured in ``benchmarks/bench_daemon.py``): no logging, no growing container and no
formatting in a normal cycle; the garbage collector is frozen and disabled around the loop (``[realtime] gc``);
supervisor events (rare: state changes and trips) are handled after the cycle's command is on the bus. Every way
out of :meth:`Daemon.run` (stop, fault, exception, fatal signal) commands the valve to null with enable off first.
"""

from __future__ import annotations

import logging
import math
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from drivers.base import IODriver
from hild.daemon.commands import Command, Mailbox, OpState, Reply, Request, decide
from hild.daemon.config import DaemonConfig
from hild.daemon.loopstats import CycleRecorder, percentiles
from hild.daemon.operation import START_TOLERANCE, Operation, Phase, ProgramRun, config_program
from hild.daemon.supervisor import Event, Fault, State, Supervisor
from hild.daemon.timing import Ticker
from hild.errors import ConfigError
from hild.host.faultfile import errno_name
from hild.host.gcpolicy import LoopGc
from hild.host.runstate import RigRecords
from hild.host.sdnotify import Notifier
from hild.host.signals import FatalSignal, SignalFlags
from hild.model import controllers
from hild.model.trajectories import SoftStart, Trajectory
from hild.telemetry.ring import TelemetryRing, TelemetryRow
from hild.telemetry.schema import controller_columns

log = logging.getLogger(__name__)

NAN = math.nan
#: Cycles that send the re-arm request (enable off) when control starts, before the valve is enabled.
REARM_CYCLES = 2
#: Null commands sent back to back on the way out (one may be lost; the amplifier applies the last).
SAFE_STOP_FRAMES = 3
#: Audits of requests refused before the loop (control-plane threads append them) published per cycle at most.
AUDITS_PER_CYCLE = 4


class Truth(Protocol):
    @property
    def y(self) -> float: ...


class LockstepPlant(Protocol):
    """An emulated rig stepped by the loop itself (``hild sim``): advance to ``now_ns``, send the sensor frames;
    ``truth.y`` is its true position at that instant."""

    @property
    def truth(self) -> Truth: ...

    def step(self, now_ns: int) -> None: ...


class RunSink(Protocol):
    """Records each program run (``hild.app.runrecord``): told on the loop's rare path when a program starts
    and ends, by cycle; it reads the rows from the ring and writes them off the loop's thread."""

    def opened(self, program: ProgramRun, cycle: int) -> None: ...
    def closed(self, cycle: int, outcome: str, reason: str) -> None: ...


class TelemetrySink(Protocol):
    def service(self, until_ns: int = 0) -> None: ...
    def status(self, status: dict[str, Any]) -> None: ...
    def event(self, kind: str, reason: str, **fields: Any) -> None: ...
    def close(self) -> None: ...


@dataclass
class RunReport:
    """What a run did: loop timing, supervisor history, bus figures (filled by :meth:`Daemon.run`)."""

    cycles: int = 0
    overruns: int = 0
    skipped: int = 0
    max_overrun_streak: int = 0
    lateness_us: dict[str, float] = field(default_factory=dict)
    compute_us: dict[str, float] = field(default_factory=dict)
    plant_step_us: dict[str, float] = field(default_factory=dict)
    final_state: str = ""
    fault: str = "NONE"
    reason: str = ""
    events: list[dict[str, Any]] = field(default_factory=list)
    active_from_cycle: int = -1
    stop_cause: str = ""
    watchdog_pets: int = 0
    realtime: str = ""
    exit_code: int = 0


class Daemon:
    """The daemon's loop around an opened :class:`~drivers.base.IODriver`.

    Parameters
    ----------
    cfg : the validated config.
    driver : the IO driver (opened by the caller, closed by :meth:`run` on the way out).
    plant : an emulated rig stepped by the loop (lock-step ``hild sim``), or None on a rig.
    ring : the telemetry ring rows go into; a private one sized to the run by default.
    telemetry : publisher serviced from the loop (Zenoh), or None.
    notifier : systemd notifier (silent when NOTIFY_SOCKET is unset).
    clock : the loop's monotonic clock [ns]; tests inject a fake one together with ``sleep``.
    wait : the resolved wait strategy (``hild.app.runtime.wait_strategy``); ``auto`` means sleep+spin here.
    controller, reference : replace the config's controller and trajectory (e.g. an identification run's safe
        controller and excitation); the controller must be built for the loop's period.
    mailbox : operator commands (:mod:`hild.daemon.commands`), taken one per cycle after the command is sent.
    stop_when_done : end the run when a program has gone home and the daemon is back in READY (``hild sim
        --program``).
    """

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
    ) -> None:
        self.cfg = cfg
        self.driver = driver
        self.plant = plant
        self.telemetry = telemetry
        self.notifier = notifier if notifier is not None else Notifier()
        self.clock = clock
        self.period_ns = cfg.loop.period_ns
        self.period_s = self.period_ns * 1e-9
        lc = cfg.loop
        self.max_cycles = round(lc.duration * lc.rate) if lc.duration > 0 else 0
        capacity = self.max_cycles + 12 * int(lc.rate) + 16 if self.max_cycles else 65536
        self.recorder = CycleRecorder(capacity)
        strategy = wait or lc.wait
        self.wait_strategy = "sleep+spin" if strategy == "auto" else strategy
        self.ticker = Ticker(
            self.period_ns,
            strategy=self.wait_strategy,
            margin_ns=round(lc.spin_margin * 1e9),
            clock=clock,
            sleep=sleep,
            recorder=self.recorder,
        )
        self.ring = ring if ring is not None else TelemetryRing(max(capacity, cfg.telemetry.ring_cycles))
        if controller is None:
            controller = controllers.make(
                cfg.control.controller,
                cfg.gains.for_controller(cfg.control.controller),
                cfg.model.nominal,
                self.period_s,
            )
        elif abs(controller.ts - self.period_s) > 1e-12:
            raise ValueError(f"controller built for ts = {controller.ts} s, the loop's period is {self.period_s} s")
        self.controller = controller
        self._ctrl_columns, unmapped = controller_columns(controller)
        if unmapped:
            log.info("controller %s: signals %s have no telemetry column", controller.name, ", ".join(unmapped))
        self.supervisor = Supervisor(cfg.safety, self.period_s, lc.overrun_streak_trip)
        # Samples the plant cannot produce are rejected in the driver (held, counted; the supervisor trips a streak).
        driver.set_plausibility(*cfg.plausibility(), self.period_s)
        self.base_reference: Trajectory = (
            reference if reference is not None else cfg.trajectories.trajectory_named(cfg.reference.trajectory)
        )
        self.reference: Trajectory = self.base_reference
        self._config_reference = self.base_reference
        #: the latch and the run file (opened, their space reserved, before the bus by the start-up, else in run)
        self.records = records if records is not None else RigRecords(cfg.safety.fault_file)
        self.fault_file = self.records.latch
        self.run_state = self.records.run
        #: a fault latched in memory whose latch file could not be written ("FAULT_NAME: reason"), or None
        self.unlatched: str | None = None
        self._marked_running = False  # this run's record is in the run file (a refused start leaves the old one)
        self.signals = SignalFlags()
        self._install_signals = install_signals
        self.report = RunReport()
        self.events: list[Event] = []
        self._status_every = max(1, round(lc.rate / cfg.telemetry.status_rate))
        self.mailbox = mailbox
        self.operation = Operation()
        self._entry_y = math.nan
        self.stop_when_done = stop_when_done
        #: commands refused before they reached the mailbox (control-plane threads append, the loop publishes)
        self.audits: deque[dict[str, Any]] = deque(maxlen=256)
        #: listeners of every event (the control socket's watch clients); called on the rare path
        self.listeners: list[Callable[[dict[str, Any]], None]] = []
        self.last_status: dict[str, Any] = {}
        self._started_once = False
        self._ref_t = 0.0
        self._status_y = math.nan
        #: program runs recorded (``[rig] runs_dir``), or None
        self.runs: RunSink | None = None
        self._run_open = False
        self._run_done = False
        self._run_stopped = False  # an operator's stop ended the program that runs

    # -- the run ---------------------------------------------------------------------------------------------
    def run(self) -> RunReport:
        """Run until stopped (signal, ``loop.duration``, or :meth:`request_stop`); returns the report."""
        if self._install_signals:
            self.signals.install()
        try:
            self._begin()
        except BaseException:  # the start is refused: the valve null all the same, nothing else sent
            self._safe_stop()
            if self._install_signals:
                self.signals.restore()
            raise
        clean = False
        try:
            with LoopGc(self.cfg.realtime.gc if self.cfg.realtime.gc != "freeze" else "freeze+disable"):
                self.notifier.ready(f"rig {self.cfg.rig.name}: control loop at {self.cfg.loop.rate:g} Hz")
                self._loop()
            clean = True
        except FatalSignal as err:
            self.report.stop_cause = str(err)
            self.report.exit_code = 128 + err.signum
            raise
        except BaseException as err:
            self.supervisor.trip(Fault.EXCEPTION, f"{type(err).__name__}: {err}", self.clock())
            self.report.stop_cause = f"exception: {type(err).__name__}: {err}"
            self.report.exit_code = 1
            raise
        finally:
            self._safe_stop()
            if clean:  # a stop, SIGTERM/SIGINT, the duration: not a crash, a kill or the watchdog's abort
                self._record_clean_stop()
            if self._install_signals:
                self.signals.restore()
        if self.signals.pending and not self.report.exit_code:  # it came during the safe stop, which went on
            self.report.exit_code = 128 + self.signals.pending
        return self.report

    def request_stop(self) -> None:
        self.signals.stop = True

    def _begin(self) -> None:
        """The previous run's records (read, their space reserved, unless the start-up did it before opening the
        bus), this run marked running, and the fault they leave latched. ``ConfigError`` naming the file and the
        errno when a record cannot be written: the daemon does not start."""
        records = self.records
        try:
            if not records.opened:
                records.open()
            self.run_state.start()
            self._marked_running = True
        except OSError as err:
            raise ConfigError(
                f"safety.fault_file = {self.cfg.safety.fault_file!r}: cannot keep the rig's records: "
                f"{err.filename}: {errno_name(err)}; refusing to start"
            ) from err
        if records.latched is not None:
            self.supervisor.latch_from_previous_run(records.latched, self.clock())
        elif records.unclean is not None:
            self.supervisor.latch_from_previous_run(
                f"the previous run did not stop cleanly ({records.unclean})", self.clock(), Fault.UNCLEAN_EXIT
            )

    def _record_failed(self, reason: str) -> None:
        """A write of the latch or the run file failed while running: a fault (the valve null from the next
        cycle on), unless one is latched already (it stays latched, in memory whatever the disk says)."""
        log.error("%s", reason)
        self.supervisor.trip(Fault.RECORD_WRITE_FAILED, reason, self.clock())

    def _record_clean_stop(self) -> None:
        """``clean stop`` in the run file, unless a fault latched in memory never reached its latch file (tried
        once more now): then the run file says so, and the next start comes up unclean, latched."""
        state = self.supervisor.state.name
        if self.unlatched is not None and self.fault_file.write(self.unlatched):
            self.unlatched = None
        try:
            if self.unlatched is None:
                self.run_state.clean_stop(state)
            else:
                self.run_state.state(f"{state}, a fault not in the latch file: {self.unlatched}", durable=True)
        except OSError as err:
            log.error(
                "cannot write the run file %s: %s (the next start counts this run as unclean)",
                self.run_state.path,
                errno_name(err),
            )

    def _loop(self) -> None:
        drv = self.driver
        sup = self.supervisor
        ctrl = self.controller
        ticker = self.ticker
        clock = self.clock
        ring = self.ring
        plant = self.plant
        tel = self.telemetry
        flags = self.signals
        notifier = self.notifier
        record_work = self.recorder.record_work
        max_cycles = self.max_cycles
        status_every = self._status_every
        period = self.period_ns
        rearm_left = 0
        controlling = False
        t0_ns = 0
        ref = self.reference.eval
        ref_end = math.inf
        ref_done = False
        mailbox = self.mailbox
        commands = mailbox._q if mailbox is not None else ()  # the loop only looks whether it is empty
        stop_when_done = self.stop_when_done
        audits = self.audits
        op = self.operation
        pos = drv.measurement.position  # the driver updates these samples in place on every read
        pres = drv.measurement.pressure
        row = TelemetryRow()
        ctrl_columns = self._ctrl_columns
        e2e_total = 0
        stale_total = 0
        stale_ns = sup.stale_ns
        n = 0
        active_start = -1
        reset_ignored = False
        ticker.start()
        while True:
            tick = ticker.wait()
            now = tick.scheduled_ns
            if flags.stop and not sup.stop_requested:
                cause = f"signal {signal.Signals(flags.stop_signal).name}" if flags.stop_signal else "stop requested"
                self.report.stop_cause = cause
                sup.request_stop(cause)
            if flags.reset:
                flags.reset = False
                if not sup.request_reset():
                    reset_ignored = True
            p0 = clock()
            if plant is not None:
                plant.step(now)
            c0 = clock()
            m = drv.read(c0)
            y = pos.y
            p1 = pres.p1
            p2 = pres.p2
            e2e_total += m.bad
            if pos.age_ns > stale_ns or pres.age_ns > stale_ns:
                stale_total += 1
            allowed = sup.check(c0, m, ticker.overrun_streak)
            u = 0.0
            enable = False
            rearm = False
            yd = yd1 = NAN
            if allowed:
                if sup.just_activated:
                    rearm_left = REARM_CYCLES
                    controlling = False
                if rearm_left:
                    rearm_left -= 1
                    rearm = True
                else:
                    p_l = p1 - p2
                    if not controlling:
                        controlling = True
                        ctrl.reset(y, p_l)
                        self.reference = (
                            SoftStart(self.base_reference, y, self.cfg.reference.soft_start)
                            if self.cfg.reference.soft_start > 0
                            else self.base_reference
                        )
                        ref = self.reference.eval
                        self._entry_y = y
                        ref_end = op.entered()
                        ref_done = False
                        t0_ns = now
                        if active_start < 0:
                            active_start = n
                    elif tick.skipped:
                        ctrl.skip(tick.skipped)  # rare: the last cycle overran; keep the observers on time
                    t_ref = (now - t0_ns) * 1e-9
                    yd, yd1, yd2, yd3 = ref(t_ref)
                    if t_ref >= ref_end:
                        ref_done = True
                    u_req = ctrl.step(y, p_l, yd, yd1, yd2, yd3)
                    u = sup.shape(u_req, y, yd, c0)
                    if u != u_req:
                        ctrl.applied(u)
                    enable = sup.state is State.ACTIVE
            else:
                controlling = False
            sup.sent(drv.write(u, enable, rearm, now_ns=c0), c0)
            state = sup.state
            drv.heartbeat(int(state), int(sup.fault), None, c0)
            c1 = clock()
            row.cycle = n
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
            ring.write(row)
            record_work(c1 - c0, c0 - p0)
            n += 1
            if sup.events:
                self._handle_events()
            if reset_ignored:  # rare path, after the command is on the bus
                reset_ignored = False
                self._reset_ignored(sup.state.name)
            if ref_done or audits or commands:  # rare: a reference's end or an operator's command
                t_next = (now + period - t0_ns) * 1e-9
                swap = self._operate(ref_done, controlling, t_next)
                ref_done = False
                if swap is not None:  # on the same time axis: a hold, resume or stop is bumpless by itself
                    self.reference, ref_end = swap
                    ref = self.reference.eval
            if n % status_every == 0 and (tel is not None or mailbox is not None):
                self._ref_t = (now - t0_ns) * 1e-9
                self._status_y = y
                self.last_status = self.status()
                if tel is not None:
                    tel.status(self.last_status)
            if tel is not None:
                tel.service(ticker.next_deadline_ns)
            if tick.lateness_ns < period and notifier.watchdog_if_due(c0):
                self.report.watchdog_pets += 1
            if state is State.STOPPED:
                break
            if stop_when_done and op.completed and state is State.READY and not sup.stop_requested:
                self.report.stop_cause = "program done"
                sup.request_stop(self.report.stop_cause)
            if max_cycles and active_start >= 0 and n - active_start >= max_cycles:
                self.report.stop_cause = f"duration {self.cfg.loop.duration:g} s reached"
                sup.request_stop(self.report.stop_cause)
            elif max_cycles and n >= max_cycles + 10 * int(self.cfg.loop.rate) and active_start < 0:
                self.report.stop_cause = "duration reached without ever becoming ACTIVE"
                sup.request_stop(self.report.stop_cause)
        self.report.active_from_cycle = active_start
        self.cycles_run = n

    # -- rare paths ------------------------------------------------------------------------------------------
    def _handle_events(self) -> None:
        for ev in self.supervisor.take_events():
            self.events.append(ev)
            try:
                if self._marked_running:
                    self.run_state.state(ev.state.name)
            except OSError as err:
                self._record_failed(f"cannot write the run file {self.run_state.path}: {errno_name(err)}")
            if ev.state is State.FAULT:
                log.error("FAULT %s: %s", ev.fault.name, ev.reason)
                if ev.fault is not Fault.LATCHED_BEFORE_START:
                    latch = f"{ev.fault.name}: {ev.reason}"
                    self.unlatched = None if self.fault_file.write(latch) else latch  # latched in memory anyway
            else:
                log.info("%s -> %s: %s", ev.previous.name, ev.state.name, ev.reason)
            if ev.previous is State.FAULT and ev.state is State.INIT:
                self.unlatched = None
                if not self.fault_file.clear():
                    self._record_failed(self.fault_file.error)
            self.notifier.status(f"{ev.state.name}: {ev.fault.name + ': ' if ev.fault else ''}{ev.reason}")
            if ev.state is not State.ACTIVE:  # out of ACTIVE the program is over (a fault drops it)
                self.operation.dropped()
                self._run_closed(ev.state, ev.reason)
            if ev.state is State.FAULT:  # and a loaded one is forgotten: after a reset it is loaded again
                self.operation.armed = None
            if ev.state is State.READY and ev.previous is State.INIT:
                self._ready_from_init()
            self._event(
                "fault" if ev.state is State.FAULT else "state",
                ev.reason,
                state=ev.state.name,
                previous=ev.previous.name,
                fault=ev.fault.name,
            )

    def _ready_from_init(self) -> None:
        """READY from INIT: autostart (``[reference] autostart``) only at the first READY of a run that never
        faulted; a reset leads to READY and stays there until an operator starts a program."""
        if self.cfg.reference.autostart and not self._started_once and not any(
            e.state is State.FAULT for e in self.events
        ):
            self._started_once = True
            program = self.operation.armed or self._default_program()
            self.base_reference = self.operation.start(program)
            self.supervisor.request_start()
            self._run_opened(program)

    def _run_opened(self, program: ProgramRun) -> None:
        """A program was started (rare path): the run record begins at this cycle."""
        self._run_stopped = False
        if self.runs is not None:
            self._run_open, self._run_done = True, False
            self.runs.opened(program, self.ring.written - 1)

    def _run_closed(self, state: State, reason: str) -> None:
        """Out of ACTIVE (or a start that never got there): the run record ends at this cycle."""
        if self.runs is not None and self._run_open:
            self._run_open = False
            self.runs.closed(self.ring.written - 1, self._outcome(state), reason)

    def _outcome(self, state: State) -> str:
        """How a program run ended, for its record: ``done`` (it ended by itself, at home), ``stopped`` (an
        operator's stop, at home), ``aborted`` (an operator's abort), ``fault`` (a trip), ``interrupted`` (the
        daemon stopped while it ran: a signal, the duration)."""
        if state is State.FAULT:
            return "aborted" if self.supervisor.fault is Fault.OPERATOR_ABORT else "fault"
        if state is State.STOPPED:
            return "interrupted"
        if state is State.READY:
            return "done" if self._run_done and not self._run_stopped else "stopped"
        return state.name.lower()

    def _default_program(self) -> ProgramRun:
        """What ``start`` without a program (and autostart) runs: the config's reference, until stopped; its home
        is the reference's offset."""
        return config_program(self._config_reference, home=self.cfg.reference.offset)

    def _entered(self, ref: Trajectory) -> Trajectory:
        """``ref`` as the loop follows it: inside the soft start from where the program was entered."""
        soft = self.cfg.reference.soft_start
        return SoftStart(ref, self._entry_y, soft) if soft > 0 and math.isfinite(self._entry_y) else ref

    def _event(self, kind: str, reason: str, **fields: Any) -> None:
        """One event to telemetry and to every listener (rare path)."""
        if self.telemetry is not None:
            self.telemetry.event(kind, reason, **fields)
        if self.listeners:
            t_s = (self.clock() - self.ticker.origin_ns) * 1e-9
            doc = {"event": kind, "reason": reason, "t_s": t_s, "cycle": self.ring.written - 1, **fields}
            for listen in self.listeners:
                listen(doc)

    def op_state(self) -> OpState:
        return self.operation.op_state(self.supervisor.state)

    def _operate(self, ref_done: bool, controlling: bool, t_next: float) -> tuple[Trajectory, float] | None:
        """The rare path of operation: a reference that may have ended, audits of refused commands, one command.
        ``t_next`` is the reference's time at the next cycle; returns the reference to follow from then on."""
        op, sup = self.operation, self.supervisor
        swap = None
        if ref_done and sup.state is State.ACTIVE and controlling:
            seg = op.new_segment(t_next)
            if seg is not None and op.program is not None and op.program.source != "config":
                self._event(
                    "program", f"{op.program.name}: segment {seg['segment']} of {seg['segments']}", **seg
                )
            again = op.finished(t_next)
            if again is not None:
                swap = (self.reference, again)
            elif op.phase is Phase.HOME:
                op.at_home()
                self._run_done = True
                sup.request_standby("at home: program done")
                self._event("program", "at home", state="READY")
            elif op.phase is Phase.RUN:
                self._event("program", f"{op.program.name if op.program else 'program'} done: going home")
                ref, end = op.go_home(t_next)
                swap = (self._entered(ref), end)
        for _ in range(AUDITS_PER_CYCLE):  # a burst of refusals is spread over cycles, never one long rare path
            if not self.audits:
                break
            audit = self.audits.popleft()  # made by the control plane: who, command, reason (strings)
            reason, who, command = audit["reason"], audit["who"], audit["command"]
            log.warning("command %s from %s refused: %s", command, who, reason)
            self._event("command", reason, command=command, who=who, accepted=False, state=self.op_state().value)
        if self.mailbox is None:
            return swap
        req = self.mailbox.poll()
        if req is None:
            return swap
        state = self.op_state()
        why = decide(req.command, state)
        detail: dict[str, Any] = {"cycle": self.ring.written - 1}  # the cycle whose rare path took it
        if why is None:
            why = self._start_refusal(req)
        if why is None:
            why, change = self._accept(req, t_next, controlling)
            swap = change or swap
            accepted = True
        else:
            accepted = False
        new_state = self.op_state().value
        if req.command is Command.STATUS:
            detail["status"] = self.status()
        req.answer(Reply(accepted, why, new_state, detail))
        what = req.text or req.command.value
        verdict = "accepted" if accepted else "refused"
        (log.info if accepted else log.warning)("command %s from %s %s: %s", what, req.who, verdict, why)
        self._event("command", why, command=what, who=req.who, accepted=accepted, state=new_state)
        return swap

    def _start_refusal(self, req: Request) -> str | None:
        """Why a ``start`` of a checked program is refused here: the actuator is no longer where the program was
        compiled and checked from (it drifted since ``load``), so its first cycles would demand a jump the check
        never saw. The config's own reference is entered from wherever it is, with the soft start."""
        if req.command is not Command.START:
            return None
        program = req.argument or self.operation.armed
        y0 = program.checked_from if program is not None else math.nan
        if not math.isfinite(y0):
            return None
        y = self.driver.measurement.position.y
        moved = abs(y - y0)
        if moved <= START_TOLERANCE:  # NaN fails too
            return None
        return (
            f"the actuator moved {moved * 1e3:.1f} mm since {program.name} was loaded and checked (from "
            f"{y0 * 1e3:+.1f} mm, now {y * 1e3:+.1f} mm; at most {START_TOLERANCE * 1e3:g} mm): load it again"
        )

    def _accept(self, req: Request, t_next: float, controlling: bool) -> tuple[str, tuple[Trajectory, float] | None]:
        """Carry out an accepted command; returns what to say and a new reference, if any."""
        op, sup, cmd = self.operation, self.supervisor, req.command
        if cmd is Command.START:
            program = req.argument or op.armed or self._default_program()
            self.base_reference = op.start(program)
            sup.request_start()
            self._run_opened(program)
            return f"starting {program.name}", None
        if cmd is Command.LOAD:
            op.armed = req.argument
            return f"loaded {req.argument.name}", None
        if cmd is Command.ABORT:
            sup.trip(Fault.OPERATOR_ABORT, f"abort by {req.who}", self.clock())
            return "aborted: valve null, OPERATOR_ABORT latched", None
        if cmd is Command.RESET:
            sup.request_reset()
            return "fault reset: INIT, then READY (a program must be started again)", None
        if cmd is Command.STATUS:
            return "", None
        if not controlling:  # still re-arming the amplifier: nothing moves yet
            return f"{cmd.value}: the amplifier is still arming, try again", None
        if cmd is Command.HOLD:
            ref, end = op.hold(t_next)
            return "held", (self._entered(ref), end)
        if cmd is Command.RESUME:
            ref, end = op.resume(t_next)
            return "resumed", (self._entered(ref), end)
        ref, end = op.go_home(t_next)  # STOP
        self._run_stopped = True
        return "stopping: going home", (self._entered(ref), end)

    def _answer_waiting(self) -> None:
        """Commands still in the mailbox when the loop ends get the STOPPED cell of the table, not a time-out."""
        if self.mailbox is None:
            return
        while (req := self.mailbox.poll()) is not None:
            why = decide(req.command, OpState.STOPPED)
            detail = {"status": self.status()} if req.command is Command.STATUS else {}
            req.answer(Reply(why is None, why or "", OpState.STOPPED.value, detail))

    def _reset_ignored(self, state: str) -> None:
        """A fault reset that arrived while nothing was latched: ignored, said so, never remembered."""
        reason = f"fault reset ignored: nothing is latched (state {state})"
        log.warning("%s", reason)
        self.notifier.status(reason)
        self._event("reset_ignored", reason, state=state)

    def status(self) -> dict[str, Any]:
        """The daemon's state for status messages and queries."""
        sup = self.supervisor
        return {
            "rig": self.cfg.rig.name,
            "state": sup.state.name,
            "fault": sup.fault.name,
            "reason": sup.reason,
            "cycles": self.ticker.cycles,
            "overruns": self.ticker.overruns,
            "max_lateness_us": self.recorder.max_lateness_ns / 1e3,
            "op_state": self.op_state().value,
            "position": self._status_y,
            "program": self.operation.progress(self._ref_t),
            "bus": self.driver.stats.as_dict() if hasattr(self.driver.stats, "as_dict") else {},
        }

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
            self._handle_events()
        self._answer_waiting()
        self._fill_report()
        if self.telemetry is not None:
            try:
                self.telemetry.close()
            except Exception:
                log.exception("closing telemetry failed")

    def _fill_report(self) -> None:
        r = self.report
        t = self.ticker
        sup = self.supervisor
        r.cycles = t.cycles
        r.overruns = t.overruns
        r.skipped = t.skipped
        r.max_overrun_streak = t.max_overrun_streak
        rec = self.recorder
        r.lateness_us = percentiles(rec.lateness()).scaled(1e-3)
        r.compute_us = percentiles(rec.work()).scaled(1e-3) if rec.work_count else {}
        if self.plant is not None and rec.work_count:
            r.plant_step_us = percentiles(rec.plant()).scaled(1e-3)
        r.final_state = sup.state.name
        r.fault = sup.fault.name
        r.reason = sup.reason
        r.events = [
            {
                "t_s": (e.time_ns - t.origin_ns) * 1e-9,
                "from": e.previous.name,
                "to": e.state.name,
                "fault": e.fault.name,
                "reason": e.reason,
            }
            for e in self.events
        ]
