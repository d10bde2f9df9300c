"""The operator's side of the daemon: its requests, the loop's events, and the records of each program run.

Everything here is the loop's rare path, taken in one call (:meth:`Operator.service`) after the cycle's command
is on the bus, and only when something waits: the supervisor's events (state changes and trips: the run file,
the fault latch, listeners), a fault reset that arrived with nothing latched, the reference reaching a segment
boundary or its end (:meth:`~hild.daemon.motion.Motion.reached_end`), audits of requests the control plane
refused, one operator request from the :class:`~hild.daemon.commands.Mailbox`, and the periodic status.

A request is decided by the command table (:data:`~hild.daemon.commands.SPECS`); an accepted command that moves
the actuator is carried out by :class:`~hild.daemon.motion.Motion` (its method of the command's name), the
others here (``_<name>``). The control plane (:meth:`Operator.plane`) validates a request's argument on its own
thread before it is submitted: a program is loaded and checked by the :class:`ProgramChecker` the daemon was
given (in a bounded process of its own: the thread waits, the GIL released), never on the loop's thread.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import uuid
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from hild.daemon.commands import SPECS, Command, Mailbox, OpState, Refused, Reply, Request, decide, mode_target
from hild.daemon.ctlsocket import ControlPlane
from hild.daemon.hydraulics import Hyd
from hild.daemon.interlocks import Interlock
from hild.daemon.operation import START_TOLERANCE, ProgramRun, TestLink, config_program
from hild.daemon.supervisor import Fault, State
from hild.errors import ConfigError
from hild.host.faultfile import errno_name
from hild.host.runstate import RigRecords

if TYPE_CHECKING:
    from hild.daemon.loop import Daemon

log = logging.getLogger(__name__)

#: Audits of requests refused before the loop (control-plane threads append them) published per cycle at most.
AUDITS_PER_CYCLE = 4


class ProgramChecker(Protocol):
    """Loads the program ``name`` (a name or a path), compiles it from ``start`` [m] (NaN: its home) and checks
    it against the daemon's config, off the loop; raises an error naming the file, the segment or the limit.
    ``resume``: (piece, count, position [m]) of a test resumed there, whose rest is checked too."""

    def __call__(self, name: str, start: float, resume: tuple[int, int, float] | None = None) -> ProgramRun: ...


class Resumer(Protocol):
    """The rest of the test whose last run record is ``run`` (a name in the runs directory), at its count,
    entered from ``position`` [m], compiled and checked off the loop (hild.app.resume); raises naming what is
    wrong (a run that is no test's, a test already done, a program changed since)."""

    def __call__(self, run: str, position: float) -> ProgramRun: ...


class Operator:
    """The rare path of ``daemon``: its operator requests (``mailbox``, answered by the table), its events and
    run records; ``checker`` checks the programs requests name (None: a request naming one is refused)."""

    def __init__(
        self,
        daemon: Daemon,
        mailbox: Mailbox | None,
        checker: ProgramChecker | None = None,
        records: RigRecords | None = None,
    ) -> None:
        self.d = daemon
        self.motion = daemon.motion
        self.mailbox = mailbox
        self.waiting: deque[Request] | tuple[()] = mailbox.waiting if mailbox is not None else ()
        self.checker = checker
        #: resumes the tests ``resume-test`` names (the start-up sets it where runs are recorded), or None
        self.resumer: Resumer | None = None
        #: commands refused before they reached the mailbox (control-plane threads append, the loop publishes)
        self.audits: deque[dict[str, Any]] = deque(maxlen=256)
        #: listeners of every event (the control socket's watch clients); called on the rare path
        self.listeners: list[Callable[[dict[str, Any]], None]] = []
        self.events = daemon.events
        self.last_status: dict[str, Any] = {}
        self.reset_ignored = ""  # why a signal's fault reset was not taken: said so on the rare path
        #: the latch and the run file (opened, their space reserved, before the bus by the start-up, else in run)
        self.records = records if records is not None else RigRecords(daemon.cfg.safety.fault_file)
        self.fault_file = self.records.latch
        self.run_state = self.records.run
        self.marked_running = False  # this run's record is in the run file (a refused start leaves the old one)
        #: a fault latched in memory whose latch file could not be written ("FAULT_NAME: reason"), or None
        self.unlatched: str | None = None
        self._status_every = max(1, round(daemon.cfg.loop.rate / daemon.cfg.telemetry.status_rate))
        self._started_once = False
        self._autostart_at_high = False  # a managed autostart: the program starts when the pressure is high
        self._run_open = False
        self._ref_t = 0.0
        self._status_y = math.nan
        self._now_ns = 0  # the deadline of the cycle whose rare path runs (a handler's time)
        self._n = 0  # that cycle's index (the hydraulics' clock)
        self._winding: str | None = None  # a stop waiting for the pressure to go down in order (its cause)
        self._hyd_seen = daemon.hydraulics.state
        self._interlock_seen = Interlock.NONE
        self.motion.on_program_end = self._program_home

    # -- the rare path, one call a cycle when something waits ------------------------------------------------
    def service(self, n: int, now_ns: int, y: float) -> None:
        d, motion = self.d, self.motion
        self._n = n
        self._now_ns = now_ns  # every handler's time (a guard's hold, an autostart from HOLDING), not a request's
        if d.supervisor.events:
            self.take_events()
        if self.reset_ignored:
            why, self.reset_ignored = self.reset_ignored, ""
            self._reset_ignored(why, d.supervisor.state.name)
        if d.station.changed:
            self._station(n)
        if d.transducers.zeroing:  # a zero averaging (it keeps the rare path awake): this cycle's reading
            d.transducers.step(self.op_state())
        if motion.due:  # the reference reached a boundary, or a detector has something (it wakes the rare path)
            det = d.detectors
            if det is not None and det.pending:
                det.service(now_ns)
            motion.reached_end(now_ns)  # looks again when next to look (a call before that time changes nothing)
        if self.audits:
            self._audits()
        if self.waiting:
            self._request(now_ns)
        if n % self._status_every == 0 and (d.telemetry is not None or self.mailbox is not None):
            self._ref_t = motion.t_ref(now_ns)
            self._status_y = y
            self.last_status = self.status()
            if d.telemetry is not None:
                d.telemetry.status(self.last_status)

    def signalled(self, n: int, now_ns: int) -> None:
        """A stop (SIGTERM, SIGINT, :meth:`Daemon.request_stop`) or a fault reset (SIGHUP) flagged by a signal,
        seen before cycle ``n`` (its deadline ``now_ns``) runs."""
        d, sup, flags = self.d, self.d.supervisor, self.d.signals
        self._n = n
        if flags.stop and not sup.stop_requested:
            cause = f"signal {signal.Signals(flags.stop_signal).name}" if flags.stop_signal else "stop requested"
            d.report.stop_cause = cause
            hyd = d.hydraulics
            if self._winding is None and hyd.mode == "managed" and hyd.closed_loop and sup.state is State.ACTIVE:
                # pressure down in order with the loop closed first (a running program holds where it is); the
                # stop follows when the unit reports off. A second stop while that goes on stops at once.
                flags.stop = False
                self._winding = cause
                if self.op_state() is OpState.RUNNING:
                    self.motion.hold(None, self.motion.t_ref(now_ns))  # from this cycle, which follows next
                hyd.off(n)
                d.station.changed = True
                self.event("hydraulics", f"{cause}: the pressure down in order first", **hyd.status())
            else:
                sup.request_stop(cause)
        if flags.reset:
            flags.reset = False
            refused, cleared, latched = self._reset_all()
            if refused is not None:
                self.reset_ignored = refused
            elif not latched and not cleared:
                self.reset_ignored = "nothing is latched"
            elif cleared:
                log.info("detectors reset by a signal: %s", ", ".join(cleared))

    def take_events(self) -> None:
        """The supervisor's events: the run file, the latch, the program dropped or autostarted, listeners."""
        d = self.d
        for ev in d.supervisor.take_events():
            self.events.append(ev)
            try:
                if self.marked_running:
                    self.run_state.state(ev.state.name)
            except OSError as err:
                self._record_failed(f"cannot write the run file {self.run_state.path}: {errno_name(err)}")
            if ev.state is State.FAULT:
                log.error("FAULT %s: %s", ev.fault.name, ev.reason)
                if ev.fault is not Fault.LATCHED_BEFORE_START:
                    # latched in memory anyway; unlatched until it is on disk (a fatal signal may cut the write short)
                    self.unlatched = f"{ev.fault.name}: {ev.reason}"
                    if self.fault_file.write(self.unlatched):
                        self.unlatched = None
            else:
                log.info("%s -> %s: %s", ev.previous.name, ev.state.name, ev.reason)
            if ev.previous is State.FAULT and ev.state is State.INIT:
                self.unlatched = None
                if not self.fault_file.clear():
                    self._record_failed(self.fault_file.error)
            d.notifier.status(f"{ev.state.name}: {ev.fault.name + ': ' if ev.fault else ''}{ev.reason}")
            if ev.state is not State.ACTIVE:  # out of ACTIVE the program is over (a fault drops it)
                self.motion.dropped()
                self._run_closed(ev.state, ev.reason)
            if ev.state is State.FAULT:  # and a loaded one is forgotten: after a reset it is loaded again
                self.motion.armed = None
            if ev.state is State.READY and ev.previous is State.INIT:
                self._ready_from_init()
            self.event(
                "fault" if ev.state is State.FAULT else "state",
                ev.reason,
                state=ev.state.name,
                previous=ev.previous.name,
                fault=ev.fault.name,
            )

    # -- the run's records and its own end ------------------------------------------------------------------
    def open_records(self) -> None:
        """The previous run's records (read, their space reserved, unless the start-up did it before opening the
        bus), this run marked running, and the fault they leave latched. ``ConfigError`` naming the file and the
        errno when a record cannot be written: the daemon does not start."""
        records, sup, clock = self.records, self.d.supervisor, self.d.clock
        try:
            if not records.opened:
                records.open()
            self.run_state.start()
            self.marked_running = True
        except OSError as err:
            raise ConfigError(
                f"safety.fault_file = {self.d.cfg.safety.fault_file!r}: cannot keep the rig's records: "
                f"{err.filename}: {errno_name(err)}; refusing to start"
            ) from err
        if records.latched is not None:
            sup.latch_from_previous_run(records.latched, clock())
        elif records.unclean is not None:
            sup.latch_from_previous_run(
                f"the previous run did not stop cleanly ({records.unclean})", clock(), Fault.UNCLEAN_EXIT
            )

    def end_records(self, clean: bool) -> None:
        """The run's end in its records, after the safe stop (the signals held): a fault latched in memory whose
        latch file was not written (its write failed, or a fatal signal cut it short) is tried once more, on every
        way out; then, on a clean one (``clean``: not a fatal signal or an exception), :meth:`clean_stop`."""
        if self.unlatched is not None and self.fault_file.write(self.unlatched):
            self.unlatched = None
        if clean:
            self.clean_stop()

    def clean_stop(self) -> None:
        """``clean stop`` in the run file, unless a fault latched in memory never reached its latch file (tried
        once more by :meth:`end_records`): then the run file says so, and the next start comes up unclean,
        latched."""
        state = self.d.supervisor.state.name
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

    def bounds(self, n: int) -> None:
        """The run's own end: a program done (``stop_when_done``), or ``loop.duration`` of ACTIVE reached."""
        d, sup, start, max_cycles = self.d, self.d.supervisor, self.motion.active_from, self.d.max_cycles
        if d.stop_when_done and self.motion.completed and sup.state is State.READY and not sup.stop_requested:
            d.report.stop_cause = "program done"
            sup.request_stop(d.report.stop_cause)
        if max_cycles and start >= 0 and n - start >= max_cycles:
            d.report.stop_cause = f"duration {d.cfg.loop.duration:g} s reached"
            sup.request_stop(d.report.stop_cause)
        elif max_cycles and n >= max_cycles + 10 * int(d.cfg.loop.rate) and start < 0:
            d.report.stop_cause = "duration reached without ever becoming ACTIVE"
            sup.request_stop(d.report.stop_cause)

    def _record_failed(self, reason: str) -> None:
        """A write of the latch or the run file failed while running: a fault (the valve null from the next
        cycle on), unless one is latched already (it stays latched, in memory whatever the disk says)."""
        log.error("%s", reason)
        self.d.supervisor.trip(Fault.RECORD_WRITE_FAILED, reason, self.d.clock())

    def _ready_from_init(self) -> None:
        """READY from INIT: with the hydraulics on (a reset after a trip that left them on), HOLDING where the
        actuator is; otherwise autostart (``[reference] autostart``) only at the first READY of a run that never
        faulted; a reset leads to READY and stays there until an operator starts a program. A tripped detector
        that would refuse an operator's ``start`` refuses the autostart too (said, and the daemon stays READY)."""
        if self.d.hydraulics.closed_loop:
            self.motion.holding()
            self.d.supervisor.request_start()
            return
        if self.d.cfg.reference.autostart and not self._started_once and not any(
            e.state is State.FAULT for e in self.events
        ):
            self._started_once = True
            hyd = self.d.hydraulics
            if hyd.mode == "managed":  # the daemon's own power unit: on first (holding), the program once high
                why = self._refused_autostart(OpState.READY)
                if why is None:
                    why = self._up("on")
                if why is not None:
                    self._say_autostart_refused(why, "READY")
                    return
                self._autostart_at_high = True
                self.event("command", "autostart: hydraulics on, then the program", command="hydraulics on",
                           who="autostart", accepted=True, state=self.op_state().value)
                return
            why = self._refused_autostart(OpState.READY)
            if why is not None:
                self._say_autostart_refused(why, "READY")
                return
            self._begin_program(self.motion.armed or self.default_program())

    def _refused_autostart(self, state: OpState) -> str | None:
        """Why the autostart's program may not start in ``state``: a tripped detector that would refuse an
        operator's ``start``, the config's force reference with no load-cell sample when it would start now
        (:meth:`_no_load_cell`, as ``start`` refuses it), a start that would jump (:meth:`_drifted`), or a
        calibration past due (:meth:`_past_due`); None if it may."""
        det = self.d.detectors
        why = det.decide(Command.START, state) if det is not None else None
        starts_now = state is OpState.HOLDING or self.d.hydraulics.mode != "managed"  # managed: once at HIGH
        if why is None and starts_now and self.motion.armed is None and self.d.cfg.reference.mode == "force":
            why = self._no_load_cell()  # it closes the loop on the load cell from its first cycle
        return why if why is not None else (self._drifted(self.motion.armed) or self._past_due())

    def _say_autostart_refused(self, why: str, state: str) -> None:
        log.warning("autostart refused: %s", why)
        self.event("command", why, command="start", who="autostart", accepted=False, state=state)

    def _autostart_program(self) -> None:
        """The autostart's hydraulics reached high pressure, holding: its program starts from there (rare path)."""
        why = self._refused_autostart(OpState.HOLDING)
        if why is None and not self.d.hydraulics.may_run:
            why = f"hydraulics {self.d.hydraulics.state.name}: not at high pressure"
        if why is not None:
            self._say_autostart_refused(why, OpState.HOLDING.value)
            return
        self._begin_program(self.motion.armed or self.default_program())

    def _begin_program(self, program: ProgramRun) -> None:
        """Start ``program``: the next ACTIVE follows it (from HOLDING: the next cycle, from the setpoint), and
        its run record begins at this cycle. A program that resumes no test begins a test of its own (its id)."""
        if program.test is None:
            program = dataclasses.replace(program, test=TestLink(uuid.uuid4().hex, start_m=program.checked_from))
        if self.op_state() is OpState.HOLDING:
            self.motion.start_from_holding(program, self._now_ns)
        else:
            self.motion.start(program)
            self.d.supervisor.request_start()
        if self.d.runs is not None:
            self._run_open = True
            self.d.runs.opened(program, self.d.ring.written - 1)

    def _program_home(self) -> None:
        """A program's run ended at home in HOLDING (the hydraulics on): its record ends here."""
        self._run_closed(State.ACTIVE, "at home: holding")

    def _run_closed(self, state: State, reason: str) -> None:
        """Out of ACTIVE (or a start that never got there): the run record ends at this cycle."""
        if self.d.runs is not None and self._run_open:
            self._run_open = False
            outcome = self._outcome(state)
            if outcome == "stopped" and self.motion.stop_why:  # who stopped it, then how it ended
                reason = f"{self.motion.stop_why}; {reason}"
            self.d.runs.closed(self.d.ring.written - 1, outcome, reason, self.motion.counters())

    def _outcome(self, state: State) -> str:
        """How a program run ended, for its record: ``done`` (it ended by itself, at home), ``stopped`` (an
        operator's stop, at home), ``aborted`` (an operator's abort), ``fault`` (a trip), ``interrupted`` (the
        daemon stopped while it ran: a signal, the duration)."""
        if state is State.FAULT:
            return "aborted" if self.d.supervisor.fault is Fault.OPERATOR_ABORT else "fault"
        if state is State.STOPPED:
            return "interrupted"
        if state in (State.READY, State.ACTIVE):  # ACTIVE: back home, HOLDING
            return "done" if self.motion.done and not self.motion.stopped else "stopped"
        return state.name.lower()

    def default_program(self) -> ProgramRun:
        """What ``start`` without a program (and autostart) runs: the config's reference, until stopped; its home
        is the reference's offset."""
        r = self.d.cfg.reference
        return config_program(self.d.config_reference, home=r.offset, mode=r.mode)

    def event(self, kind: str, reason: str, **fields: object) -> None:
        """One event to telemetry, to every listener, and (a program's event or a detector's, while a run is
        recorded) to the run's record (rare path)."""
        d = self.d
        if d.telemetry is not None:
            d.telemetry.event(kind, reason, **fields)
        if d.runs is not None and self._run_open and (kind == "detector" or "condition" in fields):
            self._record_event(kind, reason, fields)
        if self.listeners:
            t_s = (d.clock() - d.ticker.origin_ns) * 1e-9
            doc = {"event": kind, "reason": reason, "t_s": t_s, "cycle": d.ring.written - 1, **fields}
            for listen in self.listeners:
                listen(doc)

    def _record_event(self, kind: str, reason: str, fields: dict[str, Any]) -> None:
        """One row of the run's events table (:data:`hild.app.runrecord.EVENT_COLUMNS`), handed to the recorder
        (a tuple on its queue: never blocks, no file work here)."""
        d, m = self.d, self.motion
        t_s = (d.ticker.tick.scheduled_ns - d.ticker.origin_ns) * 1e-9  # the row's ``t`` of this cycle
        loop_cycle = d.ring.written - 1
        if kind == "detector":
            record = (t_s, loop_cycle, m.cycle_count, m.segment, 0, "detector", str(fields.get("detector", "")),
                      "tripped" if fields.get("tripped") else "cleared", str(fields.get("action", "")), reason)
        else:
            record = (t_s, loop_cycle, m.cycle_count, int(fields.get("segment", m.segment)),
                      int(fields.get("segment_cycle", 0)), "program", str(fields.get("event_name", "")),
                      str(fields["condition"]), str(fields.get("action", "")), reason)  # fmt: skip
        assert d.runs is not None
        d.runs.event(record)

    def op_state(self) -> OpState:
        return self.motion.op_state(self.d.supervisor.state)

    # -- requests --------------------------------------------------------------------------------------------
    def _audits(self) -> None:
        for _ in range(AUDITS_PER_CYCLE):  # a burst of refusals is spread over cycles, never one long rare path
            if not self.audits:
                break
            audit = self.audits.popleft()  # made by the control plane: who, command, reason (strings)
            reason, who, command = audit["reason"], audit["who"], audit["command"]
            log.warning("command %s from %s refused: %s", command, who, reason)
            self.event("command", reason, command=command, who=who, accepted=False, state=self.op_state().value)

    def _request(self, now_ns: int) -> None:
        """One request from the mailbox, decided by the table and carried out, answered, recorded."""
        assert self.mailbox is not None
        req = self.mailbox.poll()
        if req is None:
            return
        det = self.d.detectors
        why = decide(req.command, self.op_state()) if det is None else det.decide(req.command, self.op_state())
        detail: dict[str, Any] = {"cycle": self.d.ring.written - 1}  # the cycle whose rare path took it
        if why is None and req.command in _INTO_MOTION:  # the e-stop chain or the guard refuse what moves
            why = self.d.station.interlocks.refuses_motion(self.d.station.level) or self._pressure_refuses(req.command)
            why = None if why is None else Refused(why)
        if why is None and req.command in _NOT_WHILE_ZEROING and self.d.transducers.zeroing and req.argument != "off":
            why = Refused("a zero is averaging the load cell: wait for its answer")  # hydraulics off is never held up
        accepted = why is None
        if accepted:
            spec = SPECS[req.command]
            if not spec.moves:
                why = getattr(self, "_" + req.command.attr)(req)
            elif not self.motion.controlling:  # still re-arming the amplifier: nothing moves yet
                why = f"{req.command.value}: the amplifier is still arming, try again"
            else:
                why = getattr(self.motion, req.command.attr)(req.argument, self.motion.t_next(now_ns))
            if why is _DEFERRED:  # answered when it ends (a zero's window)
                return
            accepted = not isinstance(why, Refused)
        else:
            accepted = False
        self._answered(req, accepted, why, detail)

    def _pressure_refuses(self, command: Command) -> str | None:
        """Why ``command`` is refused at the power unit's level: with the hydraulics on, a program starts or resumes
        only at high pressure (low is for holding and jogging; on the way up or down the supply is not there)."""
        hyd = self.d.hydraulics
        if command in _PROGRAM_MOTION and hyd.closed_loop and not hyd.may_run:
            return f"hydraulics {hyd.state.name}: a program starts or resumes at high pressure (hydraulics high)"
        if command is Command.JOG and hyd.closed_loop and not hyd.may_jog:
            return f"hydraulics {hyd.state.name}: a jog moves at low or high pressure, not on the way up or down"
        return None

    def _answered(self, req: Request, accepted: bool, why: object, detail: dict[str, Any]) -> None:
        new_state = self.op_state().value
        if req.command is Command.STATUS:
            detail["status"] = self.status()
        req.answer(Reply(accepted, str(why), new_state, detail))
        what = req.text or req.command.value
        verdict = "accepted" if accepted else "refused"
        (log.info if accepted else log.warning)("command %s from %s %s: %s", what, req.who, verdict, why)
        self.event("command", str(why), command=what, who=req.who, accepted=accepted, state=new_state)

    def _start(self, req: Request) -> str:
        if self.d.supervisor.recovering:
            return Refused(_RECOVERING)
        if self.motion.force:
            return Refused("programs run in position control: hild ctl mode position first")
        force_ref = req.argument is None and self.motion.armed is None and self.d.cfg.reference.mode == "force"
        if force_ref and self.op_state() is OpState.HOLDING:
            return Refused("the config's force reference starts from READY (enters force control as it starts)")
        if force_ref and (no_cell := self._no_load_cell()) is not None:  # it closes the loop on the load cell
            return no_cell
        program = req.argument or self.motion.armed
        refused = self._drifted(program) or self._past_due()
        if refused is not None:
            return refused
        program = program or self.default_program()
        self._begin_program(program)
        past = self.d.transducers.past_due()  # past_due = "warn": said in the answer too
        return f"starting {program.name}" + (f" (warning: {'; '.join(past)})" if past else "")

    def _no_load_cell(self) -> Refused | None:
        """Why force control may not begin now: no valid, fresh load-cell sample to close the loop on."""
        frc = self.d.driver.measurement.force
        if frc.has_sample and frc.age_ns <= self.d.supervisor.stale_ns and frc.sensor == 0:
            return None
        return Refused("no valid load-cell sample (SENSOR_FORCE): force control needs the load cell")

    def _past_due(self) -> Refused | None:
        """A start refused for a calibration past its due date (``[calibration] past_due``)."""
        why = self.d.transducers.start_refused()
        return None if why is None else Refused(why)

    def _zero(self, req: Request) -> str:
        """``zero force``: the load cell's reading averaged over ``[calibration] zero_window`` and taken off
        (:mod:`hild.daemon.transducers`); answered when the window ends. Nothing moves."""
        cycle = self.d.ring.written - 1
        if self.motion.force:  # the loop closes on this reading: a new zero would move the actuator by it
            return Refused("the loop controls the force: a zero would move the actuator; hild ctl mode position first")
        assert self.mailbox is not None
        window, left = self.d.cfg.calibration.zero_window, req.deadline - self.mailbox.clock()
        if window > left:  # answered when the window ends: its client would have stopped waiting, the zero applied
            return Refused(
                f"zero: its window (calibration.zero_window = {window:g} s) is longer than the request may wait "
                f"({left:.2g} s): ask with a longer timeout (hild ctl --timeout)"
            )

        def done(accepted: bool, reason: str) -> None:
            self.event("zero", reason, channel=req.argument, accepted=accepted, calibration=self.d.transducers.record)
            self._answered(req, accepted, reason if accepted else Refused(reason), {"cycle": cycle})

        why = self.d.transducers.begin_zero(req.argument, self.op_state(), done)
        return _DEFERRED if why is None else Refused(why)

    def _resume_test(self, req: Request) -> str:
        """The rest of a test (checked off the loop: a :class:`ProgramRun` whose reference begins where the
        actuator was and whose counters go on from the test's count), started as ``start`` starts a program."""
        program: ProgramRun = req.argument
        if self.d.supervisor.recovering:
            return Refused(_RECOVERING)
        refused = self._drifted(program)
        if refused is not None:
            return refused
        self._begin_program(program)
        c = program.reference.counts
        test = program.test.test_id if program.test is not None else "?"
        return f"resuming test {test} of {program.name} at cycle {c.before[0]} of {c.total}"

    def _drifted(self, program: ProgramRun | None) -> Refused | None:
        """Why a ``start`` is refused here because its first cycles would demand a jump nothing checked: in HOLDING
        a jog still on its way to the setpoint the program is entered from; a loaded
        program whose actuator is no longer where it was compiled and checked from (it drifted since ``load``),
        or the config's own reference without a soft start (``[reference] soft_start = 0``) when the actuator
        is not where that reference begins. With a soft start the config's reference is entered from wherever
        the actuator is; a reference with no position to begin at (an open-loop excitation's) is not checked."""
        if self.op_state() is OpState.HOLDING:  # entered from the setpoint: a jog must have got there
            jog = self.motion.jogging(self.motion.t_next(self._now_ns))
            if jog is not None:
                return Refused(jog)
        if program is None and (self.motion.soft_start > 0.0 or self.d.cfg.reference.mode == "force"):
            return None  # a force reference rises from rest by itself, from the measured force
        y = self.d.driver.measurement.position.y
        y0 = self.d.config_reference.eval(0.0)[0] if program is None else program.checked_from
        moved = abs(y - y0)
        if not math.isfinite(y0) or moved <= START_TOLERANCE:  # a NaN y fails the comparison: refused
            return None
        at = f"(from {y0 * 1e3:+.1f} mm, now {y * 1e3:+.1f} mm; at most {START_TOLERANCE * 1e3:g} mm"
        if program is None:
            return Refused(
                f"the reference begins {moved * 1e3:.1f} mm from the actuator {at} with reference.soft_start = 0): "
                "set reference.soft_start, jog there, or load a program from here"
            )
        return Refused(f"the actuator moved {moved * 1e3:.1f} mm since {program.name} was loaded and checked {at}): "
                       "load it again")

    def _load(self, req: Request) -> str:
        self.motion.armed = req.argument
        return f"loaded {req.argument.name}"

    def _abort(self, req: Request) -> str:
        self.d.supervisor.trip(Fault.OPERATOR_ABORT, f"abort by {req.who}", self.d.clock())
        return "aborted: valve null, OPERATOR_ABORT latched"

    def _reset(self, _req: Request) -> str:
        """A latched fault (INIT, then READY) and the tripped detectors reset; the table takes a reset outside
        FAULT only while a detector is tripped. Nothing moves. Refused, with nothing reset, while the e-stop chain
        is open or not known closed: it would latch again in the next cycle."""
        refused, cleared, latched = self._reset_all()
        if refused is not None:
            return Refused(refused)
        said = f"detectors reset: {', '.join(repr(c) for c in cleared)}" if cleared else ""
        if latched:
            return "fault reset: INIT, then READY (a program must be started again)" + (f"; {said}" if said else "")
        if not said:  # the table takes a reset outside FAULT only while a detector is tripped
            return Refused("nothing is latched")
        return f"{said} (nothing moves)"

    def _reset_all(self) -> tuple[str | None, list[str], bool]:
        """A reset (a command or SIGUSR1): refused, with nothing reset, while the e-stop chain is open or not known
        closed in the newest cycle's read (why); else the tripped detectors reset (their names) and the latched
        fault: the supervisor's, a limit recovery if the loop can hold where the actuator is, and a faulted
        power-unit sequence back to off with it (its pressure stays off until ``hydraulics on``); whether the
        supervisor took it."""
        d = self.d
        if d.station.level is Interlock.ESTOP:
            return f"e-stop: {d.station.interlocks.reason}: close the chain first, then reset", [], False
        cleared = d.detectors.reset() if d.detectors is not None else []
        hyd = d.hydraulics
        if not d.supervisor.request_reset(recover=hyd.closed_loop):
            return None, cleared, False
        hyd.reset(self._n)
        return None, cleared, True

    def _status(self, _req: Request) -> str:
        return ""

    def _mode(self, req: Request) -> str:
        """``mode position|force|force:N`` in HOLDING: the other law takes over from the next cycle, bumpless
        (:meth:`Motion.switch`); the force law only with a ``[control] force_controller`` and a load cell read."""
        d, motion = self.d, self.motion
        to_force, target = mode_target(req.argument)
        if not motion.controlling:
            return Refused("mode: the amplifier is still arming, try again")
        if to_force == motion.force and (not to_force or math.isnan(target)):
            return Refused(f"already in {'force' if to_force else 'position'} control")
        m = d.driver.measurement
        frc, pos, pres = m.force, m.position, m.pressure
        if to_force:
            if motion.force_law is None:
                return Refused("no force law: set [control] force_controller (eso-force or pid-force)")
            if (no_cell := self._no_load_cell()) is not None:
                return no_cell
            fmax = d.cfg.safety.force_max
            if not math.isnan(target) and abs(target) > fmax:
                return Refused(f"force {target:+.1f} N beyond +-{fmax:.1f} N (safety.force_max)")
        t = motion.t_next(self._now_ns)
        if to_force and motion.force:  # a new force setpoint: a ramp from where the reference is
            return motion.force_to(target, t)
        return motion.switch(to_force, target, t, pos.y, pres.p1 - pres.p2, frc.f, d.supervisor.last_u)

    def _hydraulics(self, req: Request) -> str:
        """``hydraulics on|off|low|high``: the power unit's sequence (:mod:`hild.daemon.hydraulics`). Up from off
        the loop closes first: HOLDING where the actuator is, then pressure. In FAULT only ``off``."""
        d, level, n = self.d, req.argument, self._n
        hyd = d.hydraulics
        if level != "off" and d.supervisor.state is State.FAULT:
            return Refused(_LATCHED)
        why = self._up(level)
        if why is not None:
            return Refused(why)
        return f"hydraulics {level}: {hyd.state.name}"

    def _up(self, level: str) -> str | None:
        """The power unit's sequence to ``level`` (on, off, low, high); up from off the loop closes first,
        HOLDING where the actuator is, then pressure. Why not, or None."""
        d = self.d
        hyd = d.hydraulics
        was_off = not hyd.closed_loop
        why = getattr(hyd, level)(self._n)
        if why is not None:
            return why
        if was_off and hyd.closed_loop:  # OFF -> CLOSING: hold where it is, then the unit is asked
            self.motion.holding()
            d.supervisor.request_start()
        d.station.changed = True
        return None

    def _station(self, n: int) -> None:
        """The hydraulics' sequence or the interlocks changed (rare path): act, and tell."""
        d = self.d
        d.station.changed = False
        hyd, sup = d.hydraulics, d.supervisor
        if hyd.state is not self._hyd_seen:
            self._hyd_seen = hyd.state
            if self._autostart_at_high and hyd.state not in _ON_THE_WAY_UP:  # high, or off / a fault: no program
                if hyd.state is Hyd.HIGH and self.op_state() is OpState.HOLDING:
                    self._autostart_program()
                self._autostart_at_high = False
            if self._winding is not None and hyd.state in (Hyd.OFF, Hyd.FAULT):  # down: now the stop
                sup.request_stop(self._winding)
            if hyd.state is Hyd.FAULT:
                sup.trip(Fault.HYDRAULICS, hyd.fault_reason, d.clock())
            elif hyd.state is Hyd.OFF and sup.state is State.ACTIVE:  # the unit is off: the loop opens
                sup.request_standby("hydraulics off")
            self.event("hydraulics", hyd.state.name, **hyd.status())
        level = d.station.level
        if level is not self._interlock_seen:
            self._interlock_seen = level
            if d.station.interlocks.holds(level) and self.op_state() is OpState.RUNNING:
                self.motion.hold(None, self.motion.t_next(self._now_ns))
            self.event("interlock", d.station.interlocks.reason if level else "inputs closed", level=level.name)

    def answer_waiting(self) -> None:
        """Commands still in the mailbox when the loop ends get the STOPPED cell of the table, not a time-out."""
        self.d.transducers.cancel("the daemon is stopping")
        if self.mailbox is None:
            return
        while (req := self.mailbox.poll()) is not None:
            why = decide(req.command, OpState.STOPPED)
            detail = {"status": self.status()} if req.command is Command.STATUS else {}
            req.answer(Reply(why is None, why or "", OpState.STOPPED.value, detail))

    def _reset_ignored(self, why: str, state: str) -> None:
        """A signal's fault reset that was not taken (nothing latched, the e-stop chain open): said so, never
        remembered."""
        reason = f"fault reset ignored: {why} (state {state})"
        log.warning("%s", reason)
        self.d.notifier.status(reason)
        self.event("reset_ignored", reason, state=state)

    def status(self) -> dict[str, object]:
        """The daemon's state for status messages and queries."""
        d = self.d
        sup, st = d.supervisor, d.station
        return {
            "rig": d.cfg.rig.name,
            "state": sup.state.name,
            "fault": sup.fault.name,
            "reason": sup.reason,
            "cycles": d.ticker.cycles,
            "overruns": d.ticker.overruns,
            "max_lateness_us": d.recorder.max_lateness_ns / 1e3,
            "op_state": self.op_state().value,
            "position": self._status_y,
            "program": self.motion.progress(self._ref_t),
            "hydraulics": d.hydraulics.status(),
            "control": "force" if self.motion.force else "position",
            "interlock": {"level": st.level.name, "reason": st.interlocks.reason if st.level else ""},
            "bus": d.driver.stats.as_dict() if hasattr(d.driver.stats, "as_dict") else {},
            "detectors": d.detectors.status() if d.detectors is not None else [],
            "calibration": d.transducers.record,
        }

    # -- the control plane's side (its threads, never the loop's) --------------------------------------------
    def validate(self, command: Command, doc: dict[str, object]) -> object:
        """A request's argument, checked off the loop: a program named by ``start``/``load`` is loaded and
        checked by the checker, from the position of the last status (``ConfigError`` naming the file, the
        segment or the limit otherwise); an argument the command's spec does not check is passed as it is."""
        arg = SPECS[command].argument
        if arg is None or arg.key not in doc:
            return None  # parse_request refuses an argument where none belongs, a missing one, a wrong type
        if not arg.checked:
            return doc[arg.key]
        if command is Command.RESUME_TEST:
            if self.resumer is None:
                raise ValueError(
                    f"{command.value}: this daemon records no runs ([rig] runs_dir), so it resumes no test"
                )
            return self.resumer(doc[arg.key], self.last_status.get("position", math.nan))
        if self.checker is None:
            raise ValueError(f"{command.value}: this daemon checks no {arg.key}s")
        return self.checker(doc[arg.key], self.last_status.get("position", math.nan))

    def refused(self, who: str, command: str, reason: str) -> None:
        """A request refused before the loop saw it: an audit event, published by the loop."""
        self.audits.append({"who": who, "command": command, "reason": reason})

    def plane(self) -> ControlPlane:
        """The control plane (local socket and remote control alike): requests validated on the transport's
        threads, decided by the loop; a request refused before the loop saw it is an audit event."""
        assert self.mailbox is not None
        return ControlPlane(
            self.mailbox,
            self.validate,
            status=lambda: dict(self.last_status),
            state=lambda: self.op_state().value,
            on_refused=self.refused,
        )

#: Commands an open e-stop chain or guard refuses (hold, stop, abort and hydraulics off never are).
_INTO_MOTION = (Command.START, Command.RESUME, Command.JOG, Command.RESUME_TEST, Command.MODE)
#: Commands that play a program: with the hydraulics on, only at high pressure (Hydraulics.may_run).
_PROGRAM_MOTION = (Command.START, Command.RESUME, Command.RESUME_TEST)
#: Commands refused while a zero averages (the load must not change under it; ``hydraulics off`` is taken, and
#: the zero is abandoned as the state changes).
_NOT_WHILE_ZEROING = (
    Command.START, Command.RESUME, Command.JOG, Command.HYDRAULICS, Command.MODE, Command.ZERO, Command.RESUME_TEST
)
_DEFERRED = Refused("answered when it ends")
_LATCHED = "a fault is latched: only hydraulics off is taken; reset it first"
_RECOVERING = "limit recovery: the actuator is outside the position limits; jog it back inside first"
#: The power unit's states on its way up to high pressure (a managed autostart waits through them)
_ON_THE_WAY_UP = frozenset((Hyd.CLOSING, Hyd.TO_LOW, Hyd.LOW, Hyd.TO_HIGH))
