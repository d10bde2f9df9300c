"""Motion: whether the actuator moves and along which reference, from the first ACTIVE cycle to the program's home.

One object holds all of it: the re-arming of the amplifier when ACTIVE begins, the soft start from the measured
position, the program's phase (run, hold, home), the reference the loop follows and its time origin ``t0``, and
the reference swaps a command or a program's end make. The loop asks it once a cycle (:meth:`Motion.follow`) for
the reference's value; everything else happens on the rare path.

The supervisor still owns safety (every limit holds whatever runs); this only chooses the reference. Every
program, and the config's own ``[reference]`` trajectory run as a one-segment program, is a
:class:`~hild.model.program.ProgramReference` on the loop's time axis (t = 0 where the program was entered), so
each command is bumpless and keeps the reference on its checked path:

* ``start``: the program's reference, entered with the soft start from the measured position;
* ``hold``: program time slows to a stop (velocity to zero along the path), the loop keeps controlling;
* ``resume``: the mirror image, back to full speed where it was frozen;
* ``stop``, and the end of a program: brake along the path, ramp to the program's home at its stop velocity,
  then READY (valve null, enable off), or HOLDING there when the hydraulics hold the loop closed;
* HOLDING: ACTIVE with no program, the loop closed at a setpoint (entered where the actuator is, without a
  soft start); ``jog`` moves the setpoint by a step at :data:`~hild.daemon.operation.STOP_VELOCITY`, and a
  ``start`` there enters the program from the setpoint (its soft start blends from rest there);
* ``mode force`` (HOLDING, with a ``[control] force_controller``): the force law takes over bumplessly (reset
  at the measured position, pressure and force, and the position law's last command) and holds the measured
  force, or ramps to a given one at :data:`FORCE_RATE`; ``mode position`` hands back the same way to the
  position law (:meth:`~hild.model.controllers.base.Controller.take_over`), holding the measured position. In
  force control the reference is in newtons, programs and jogs are refused, and leaving ACTIVE ends it.
* a program's segments of ``mode = "force"``: at each change of mode the rare path hands the loop to the other
  law before the cycle that plays the new mode's first sample, the same way (:meth:`Motion.change_mode`), and
  the new mode's reference begins at the measured value (:meth:`ProgramReference.enter_mode`); a stop, or the
  program's end, in a force segment hands back to the position law holding the measured position, then goes
  home. A watched force sine's detector is fed the measured force.

A command that moves the actuator is a method of :class:`Motion` named as the command (``hold``, ``resume``,
``stop``), called on the rare path with the command's argument and the reference time of the next cycle; it
returns what the reply says.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import Enum
from typing import TYPE_CHECKING, Any

from hild.daemon.commands import OpState, Refused
from hild.daemon.cyclic import CyclicWatch
from hild.daemon.hydraulics import Hydraulics
from hild.daemon.operation import ACCELERATION, FORCE_ACCELERATION, FORCE_RATE, STOP_VELOCITY, ProgramRun
from hild.daemon.supervisor import State, Supervisor
from hild.model import controllers
from hild.model.peakvalley import PeakValleyDetector
from hild.model.reference import ProgramReference, _Tail, stop_reference
from hild.model.trajectories import SoftStart, Trajectory

if TYPE_CHECKING:
    from drivers.signals import MeasurementBase

#: Cycles that send the re-arm request (enable off) when control starts, before the valve is enabled.
REARM_CYCLES = 2
#: How often the loop looks again whether a held or resumed program has ended [s].
RECHECK_S = 0.01
#: Counted segments the counters list (status, events, the run record: the first ones; a status stays small).
PER_SEGMENT_SHOWN = 16
#: HOLDING: how far the reference may be from the setpoint for a jog to count as over [m] (a start enters there).
JOG_DONE = 1e-6


class Phase(Enum):
    IDLE = "idle"
    RUN = "run"
    HOLD = "hold"
    HOME = "home"
    HOLDING = "holding"


class Motion:
    """The reference side of ACTIVE, for a loop of period ``period_ns``.

    ``reference`` is what the first entry follows (the config's, until a program is started); ``soft`` [s] the
    entry's soft start; ``event(kind, reason, **fields)`` tells listeners of a program's progress (rare path)."""

    def __init__(
        self,
        controller: controllers.Controller,
        supervisor: Supervisor,
        reference: Trajectory,
        *,
        period_ns: int,
        soft: float,
        event: Callable[..., None] | None = None,
        force_law: controllers.ForceController | None = None,
        measurement: MeasurementBase | None = None,
        armed: ProgramRun | None = None,
        hydraulics: Hydraulics | None = None,
        inputs: Callable[[str], int] | None = None,
    ) -> None:
        self.ctrl = controller
        self.force_law = force_law  # the law ``mode force`` switches to (None: no force control)
        self.force = False  # the loop controls the force: the reference is in N (:meth:`switch`)
        #: the driver's force sample (``.f``), read when a force reference is entered, and its position and
        #: pressure samples (``.y``; ``.p1``, ``.p2``), read at a program's change of mode (None: no driver)
        self.load_cell: Any = getattr(measurement, "force", None)
        self.position: Any = getattr(measurement, "position", None)
        self.pressure: Any = getattr(measurement, "pressure", None)
        #: the program has segments of both modes: the rare path looks for a change of mode at each look
        self.modal = False
        #: the watched sine is a force sine: its detector is fed the measured force, and a stiffness event's
        #: extremes (f_hi, f_lo) are the position's
        self.watch_force = False
        #: what a change of mode on the entry cycle (the hot path) has to say: told on the rare path after it
        self._deferred: list[tuple[str, str, dict[str, Any]]] = []
        self.sup = supervisor
        self.period_ns = period_ns
        self.soft_start = soft
        self.event: Callable[..., None] = event or _nothing
        self.base: Trajectory = reference  # what the next entry follows
        self.reference: Trajectory = reference  # what the loop follows now
        self._eval = reference.eval
        self.end = math.inf  # reference time [s] at which the rare path looks at the reference again
        self.due = False  # that time has come, or a detector asks (detector_actions): the rare path looks
        self.engaged = False  # the last cycle was ACTIVE
        self.controlling = False  # re-arming is over: the controller commands the valve
        self._rearm_left = 0
        self.t0_ns = 0
        self.entry_y = math.nan
        self.active_from = -1  # the cycle of the first entry, -1 before
        self.phase = Phase.IDLE
        self.armed: ProgramRun | None = armed  # loaded, started by a ``start`` without a program
        self.program: ProgramRun | None = None
        self.ref: ProgramReference | None = None
        self.completed = 0
        self.done = False  # the program ran to its end and went home by itself
        self.stopped = False  # an operator's stop ended it
        self.stop_why = ""  # who stopped it (an operator, an event, a detector): its run record's reason says so
        self._segment = -1
        #: the peak/valley detector of the sine segment watched per cycle (fed each cycle), or None
        self.watch: PeakValleyDetector | None = None
        #: a stiffness event is watched: the hot path keeps the load cell's highest and lowest force since the
        #: rare path last took them (a NaN sample compares false and is left out)
        self.track_force = False
        self.f_hi = -math.inf
        self.f_lo = math.inf
        self.cyclic = CyclicWatch(self)  # its rare path: compensation and the program's events
        if inputs is not None:  # the station's inputs a program's ``input`` event watches
            self.cyclic.inputs = inputs
        #: the power unit's sequence: while it holds the loop closed, a program's end comes back to HOLDING
        self.hydraulics: Hydraulics | None = hydraulics
        self.setpoint = math.nan  # HOLDING: where the loop holds [m]
        #: told when a program's run ends in HOLDING (the operator closes its record); no argument
        self.on_program_end: Callable[[], None] = _nothing
        # the test's cycle counters (hild.model.counts): the loop counts on ``counted`` (None: nothing counts);
        # ``segment`` and ``cycle_count`` go into the row; a stop freezes them, the program's end zeroes them
        self.counted: ProgramReference | None = None
        self.segment = 0
        self.cycle_count = 0
        self._counting: ProgramReference | None = None  # the last counted reference, until the program is over
        self._final: dict[str, Any] = {}  # the counters the last program run ended with

    # -- per cycle (hot) ----------------------------------------------------------------------------------------
    def force_command(self, y: float, p_l: float, r: tuple[float, ...], now_ns: int) -> float:
        """Force control's command this cycle for :meth:`follow`'s force reference ``r`` [N and its derivatives]:
        the force law on the load cell's sample, shaped by the supervisor (its following error in N)."""
        law = self.force_law
        f = self.load_cell.f
        fd, fd1, fd2, fd3 = r
        u_req = law.step(y, p_l, f, fd, fd1, fd2, fd3)  # type: ignore[union-attr]
        u = self.sup.shape(u_req, f, fd, now_ns)
        if u != u_req:
            law.applied(u)  # type: ignore[union-attr]
        return u

    def follow(self, cycle: int, now_ns: int, y: float, p_l: float, skipped: int) -> tuple[float, ...] | None:
        """An ACTIVE cycle: the reference ``(yd, yd1, yd2, yd3)`` at ``now_ns``, or None while the amplifier is
        asked to re-arm (the first :data:`REARM_CYCLES` cycles of each ACTIVE). The first controlled cycle
        resets the controller bumplessly at ``(y, p_l)`` and enters the reference there (``t0``)."""
        if self.controlling:  # the common path first: controlling (hence engaged), re-arming over
            if skipped:  # rare: the last cycle overran; keep the observers on time
                (self.force_law if self.force else self.ctrl).skip(skipped)  # type: ignore[union-attr]
        else:
            if not self.engaged:
                self.engaged = True
                self._rearm_left = REARM_CYCLES
            if self._rearm_left:
                self._rearm_left -= 1
                return None
            self._enter(cycle, now_ns, y, p_l)
        t = (now_ns - self.t0_ns) * 1e-9
        if t >= self.end:
            self.due = True
        w = self.watch
        if w is not None:
            if self.watch_force:  # a force sine: the detector on the force, a stiffness event's extremes on y
                f = self.load_cell.f
                if w.feed(t, f):
                    self.due = True
                if self.track_force:
                    if y > self.f_hi:
                        self.f_hi = y
                    if y < self.f_lo:
                        self.f_lo = y
            else:
                if w.feed(t, y):  # a turning point of a watched sine: the rare path takes it
                    self.due = True
                if self.track_force:  # a stiffness event: the load cell's extremes this cycle (two float compares)
                    f = self.load_cell.f
                    if f > self.f_hi:
                        self.f_hi = f
                    if f < self.f_lo:
                        self.f_lo = f
        r = self._eval(t)
        c = self.counted
        if c is not None:  # the test's count: the cursor and program time eval left, a few lookups, one int()
            i = c._i
            k = c.n_before[i]
            rate = c.n_rate[i]
            if rate:
                done = int((c._s - c.starts[i]) * rate + 1e-9)
                if done > 0:
                    n = c.n_cycles[i]
                    k += done if done < n else n
            self.cycle_count = k
            self.segment = c.n_seg[i]
        return r

    def release(self) -> None:
        """A cycle outside ACTIVE: nothing is controlled; the next ACTIVE re-arms first, in position control."""
        self.engaged = False
        self.controlling = False
        if self.force:
            self.force = False
            self.sup.force_control(False)

    def _enter(self, cycle: int, now_ns: int, y: float, p_l: float) -> None:
        self.controlling = True
        self.ctrl.reset(y, p_l)
        if self.phase is Phase.HOLDING:  # hold where the actuator is: no move, no soft start
            self._hold_at(0.0, y)
        elif self.program is not None and self.program.mode == "force":  # a force reference: the force law
            assert self.load_cell is not None
            f = self.load_cell.f
            self._to_force(y, p_l, f, 0.0)
            y = f  # entered (and its soft start blended) from the measured force
            self._swap(SoftStart(self.base, y, self.soft_start) if self.soft_start > 0 else self.base, self.entered())
        else:
            self._swap(SoftStart(self.base, y, self.soft_start) if self.soft_start > 0 else self.base, self.entered())
        self.entry_y = y
        self.due = False
        self.t0_ns = now_ns
        if self.active_from < 0:
            self.active_from = cycle
        if self.modal and self.phase is Phase.RUN:  # a program that begins with a force segment: from this cycle
            self.change_mode(0.0, u0=0.0, defer=True)

    # -- rare path ------------------------------------------------------------------------------------------
    def t_next(self, now_ns: int) -> float:
        """The reference's time at the cycle after ``now_ns`` [s]."""
        return (now_ns + self.period_ns - self.t0_ns) * 1e-9

    def t_ref(self, now_ns: int) -> float:
        return (now_ns - self.t0_ns) * 1e-9

    def _swap(self, reference: Trajectory, end: float) -> None:
        """Follow ``reference`` from the next cycle on (same time axis: bumpless by itself); look again at ``end``."""
        self.reference = reference
        self._eval = reference.eval
        self.end = end

    def _entered(self, ref: Trajectory) -> Trajectory:
        """``ref`` as the loop follows it: inside the soft start from where the program was entered."""
        soft = self.soft_start
        return SoftStart(ref, self.entry_y, soft) if soft > 0 and math.isfinite(self.entry_y) else ref

    def reached_end(self, now_ns: int) -> None:
        """The reference reached the time :meth:`follow` was told to look at (``due``): a segment began, or the
        program ended (then home), or the move home ended (then READY)."""
        self.due = False
        while self._deferred:  # what the entry cycle's change of mode said
            kind, reason, fields = self._deferred.pop(0)
            self.event(kind, reason, **fields)
        if self.sup.state is not State.ACTIVE or not self.controlling:
            return
        t = self.t_next(now_ns)
        if self.modal:
            self.change_mode(t)
        self.cyclic.service(t)  # a watched sine's turning point: compensation, events (which may move the program)
        seg = self.new_segment(t)
        if seg is not None and self.ref is not None:
            seg.update(self.ref.count_at(t))
        if seg is not None and self.program is not None and self.program.source != "config":
            self.event("program", f"{self.program.name}: segment {seg['segment']} of {seg['segments']}", **seg)
        again = self.finished(t)
        if again is not None:
            self.end = again
        elif self.phase is Phase.HOME:
            self.completed += 1
            self.done = True
            if self.hydraulics is not None and self.hydraulics.closed_loop:  # the loop holds at home
                assert self.ref is not None
                self._hold_at(t, self.ref.final[0])
                self.on_program_end()
                self.event("program", "at home: holding", state="HOLDING")
                return
            self._idle()
            self.sup.request_standby("at home: program done")
            self.event("program", "at home", state="READY")
        elif self.phase is Phase.RUN:
            counted = self.ref.count_at(t) if self.ref is not None else {}
            self.event("program", f"{self.program.name if self.program else 'program'} done: going home", **counted)
            self._home(t)

    def op_state(self, state: State) -> OpState:
        if state is not State.ACTIVE:
            return OpState(state.name)
        return _OP_STATES.get(self.phase, OpState.RUNNING)

    def start(self, program: ProgramRun) -> None:
        """The program the next entry follows (its soft start from the measured position is :meth:`follow`'s)."""
        self.program = program
        self.ref = self.base = program.reference
        self.modal = program.mode == "position" and bool(program.reference.mode_marks())
        self.phase = Phase.RUN
        self._segment = -1
        self.cyclic.begin()
        self.done = self.stopped = False
        self.stop_why = ""
        self._count(self.ref)

    def start_from_holding(self, program: ProgramRun, now_ns: int) -> None:
        """``start`` while HOLDING (ACTIVE, controlling): the program is entered at the next cycle from the
        setpoint at rest, through its soft start; the controller keeps its state (bumpless in the command)."""
        self.start(program)
        self.t0_ns = now_ns + self.period_ns
        self.entry_y = self.setpoint
        self._swap(self._entered(program.reference), self.entered())
        self.due = False
        if self.modal:  # one that begins with a force segment: from the next cycle
            self.change_mode(0.0)

    def jogging(self, t: float) -> str | None:
        """HOLDING: why a program may not be entered from the setpoint at ``t`` (the next cycle's time) because a
        jog is still on its way there (its entry would step the reference to the setpoint), else None."""
        if self.phase is not Phase.HOLDING or self.force or not self.controlling:  # re-arming: entered where it is
            return None
        y = self.reference.eval(t)[0]
        if abs(y - self.setpoint) <= JOG_DONE:
            return None
        return f"a jog is under way (at {y * 1e3:+.3f} mm, to {self.setpoint * 1e3:+.3f} mm): start once it is there"

    def holding(self) -> None:
        """The next ACTIVE holds where the actuator is (the hydraulics came on, or a reset with them on)."""
        self._count(None)
        self.modal = False
        self.phase = Phase.HOLDING
        self.program = self.ref = None
        self.done = self.stopped = False
        self.stop_why = ""

    def _hold_at(self, t: float, y: float) -> None:
        """Hold at ``y`` from reference time ``t`` on (rest there: the state a program's home ends in)."""
        self._count(None)
        self.modal = False  # no program: no change of mode
        self.phase = Phase.HOLDING
        self.program = None
        self.setpoint = y
        self.ref = stop_reference(t, (y, 0.0, 0.0, 0.0), home=y, stop_velocity=STOP_VELOCITY, acceleration=ACCELERATION)
        self._swap(self.ref, math.inf)

    def entered(self) -> float:
        """The loop began following the program: ask at once (the first segment's event), then at each boundary."""
        return 0.0 if self.ref is not None else math.inf

    # -- the commands that move (called with the command's argument and the next cycle's reference time) ------
    def hold(self, _argument: object, t: float) -> str:
        assert self.ref is not None
        self.ref = self.ref.hold_at(t)
        self.phase = Phase.HOLD
        # a brake that runs into a change of mode: the rare path looks before the cycle that crosses it
        self._swap(self._entered(self.ref), self._mode_deadline(t) if self.modal else math.inf)
        self._count(_counted(self.ref))
        return "held"

    def resume(self, _argument: object, t: float) -> str:
        assert self.ref is not None
        self.ref = self.ref.resume(t)
        self.phase = Phase.RUN
        self._swap(self._entered(self.ref), self._next_check(t))
        self._count(_counted(self.ref))
        return "resumed"

    def jump(self, to: int, t: float) -> str:
        """A program's event: go on with top-level segment ``to`` (1: the first), braking along the path and
        ramping to where it begins (:meth:`ProgramReference.jump`)."""
        assert self.ref is not None
        self.ref = self.ref.jump(t, to - 1)
        self.phase = Phase.RUN
        self._swap(self._entered(self.ref), self._next_check(t))
        return f"jumping to segment {to}"

    def end_program(self, t: float) -> None:
        """A program's event: the program ends here as if played to its end (home, then done)."""
        self._home(t)

    def running(self) -> bool:
        """A program plays (not held, not going home)."""
        return self.phase is Phase.RUN and self.ref is not None

    def running_program(self) -> bool:
        return self.phase in (Phase.RUN, Phase.HOLD) and self.ref is not None

    def stop(self, _argument: object, t: float, why: str = "an operator's stop") -> str:
        self._home(t)
        self.stopped, self.stop_why = True, why
        return "stopping: going home"

    def switch(self, to_force: bool, target: float, t: float, y: float, p_l: float, f: float, u0: float) -> str:
        """HOLDING: hand the loop to the force law (``to_force``) or back to the position law from the next cycle,
        at reference time ``t``, bumpless: the new law starts from the measured ``y``, ``p_l``, ``f`` and the
        last command ``u0``, and holds the measured value (the force: or ramps to ``target`` N at
        :data:`FORCE_RATE`; NaN: hold)."""
        if to_force:
            self._to_force(y, p_l, f, u0)
            self._force_ramp(t, (f, 0.0, 0.0, 0.0), f if math.isnan(target) else target)
            if math.isnan(target):
                return f"force control: holding {f:+.1f} N"
            return f"force control: from {f:+.1f} N to {target:+.1f} N at {FORCE_RATE:g} N/s"
        self._hand_to_position(y, p_l, u0)
        self._hold_at(t, y)
        return f"position control: holding {y * 1e3:+.3f} mm"

    def force_to(self, target: float, t: float) -> str:
        """In force control: a new setpoint ``target`` [N], ramped at :data:`FORCE_RATE` from the reference's
        state at ``t`` (NaN: hold where the reference is)."""
        state = self.reference.eval(t)
        home = state[0] if math.isnan(target) else target
        self._force_ramp(t, state, home)
        return f"force control: to {home:+.1f} N at {FORCE_RATE:g} N/s"

    def _force_ramp(self, t: float, state: tuple[float, ...], target: float) -> None:
        self.setpoint = target
        self.ref = stop_reference(t, state, home=target, stop_velocity=FORCE_RATE, acceleration=FORCE_ACCELERATION)
        self._swap(self.ref, math.inf)

    def jog(self, step: float, t: float) -> str:
        """HOLDING: move the setpoint by ``step`` [m] at :data:`STOP_VELOCITY`, from the reference's state now
        (a jog during a jog starts from where that one is), inside ``[safety]``'s position limits."""
        if self.force:
            return Refused("jog: the loop is in force control; hild ctl mode position first")
        lim = self.sup.limits
        state = self.reference.eval(t)
        target = self.setpoint + step
        if self.sup.recovering:  # outside the limits after a reset: only back toward them
            out = _outside(lim.position_min, lim.position_max, self.setpoint)
            if _outside(lim.position_min, lim.position_max, target) >= out:
                return Refused(
                    f"jog to {target * 1e3:+.3f} mm: limit recovery takes only a jog back toward the position "
                    f"limits [{lim.position_min * 1e3:+.3f}, {lim.position_max * 1e3:+.3f}] mm"
                )
        elif not lim.position_min < target < lim.position_max:
            return Refused(
                f"jog to {target * 1e3:+.3f} mm: outside the position limits "
                f"[{lim.position_min * 1e3:+.3f}, {lim.position_max * 1e3:+.3f}] mm"
            )
        self.setpoint = target
        self.ref = stop_reference(t, state, home=target, stop_velocity=STOP_VELOCITY, acceleration=ACCELERATION)
        self._swap(self.ref, math.inf)
        return f"jogging to {target * 1e3:+.3f} mm at {STOP_VELOCITY * 1e3:g} mm/s"

    def _home(self, t: float) -> None:
        """Brake along the path, then ramp home at the program's stop velocity. In a program's force segment the
        position law takes over first (bumpless, holding the measured position) and goes home from there."""
        assert self.ref is not None
        self.counted = None  # the count stops where the program does: a cycle the brake cuts short is not done
        if self.force and self.modal:
            y = self._to_position()
            self.ref = self.ref.stop_to_home(t, (y, 0.0, 0.0, 0.0))
            self.entry_y = math.nan
            self.event("mode", f"position control: holding {y * 1e3:+.3f} mm, then home", mode="position")
        elif self.modal:  # braking along the path could run on into a force segment: brake from the state instead
            self.ref = self.ref.stop_to_home(t, self._position_state(t))
            self.entry_y = math.nan  # the state is the one followed (inside its soft start, if any)
        else:
            self.ref = self.ref.stop_to_home(t)
        self.phase = Phase.HOME
        self._swap(self._entered(self.ref), self.ref.duration)

    # -- a program's changes of mode (rare path) ----------------------------------------------------------------
    def change_mode(self, t: float, u0: float | None = None, defer: bool = False) -> None:
        """If the piece the program plays at ``t`` (the next cycle's reference time) controls the other quantity
        than the loop does: the other law takes over from that cycle, bumpless (reset at the measured position,
        pressure and force and the last command ``u0``, default the supervisor's last), and the reference is
        the new mode's from the measured value (:meth:`ProgramReference.enter_mode`). A force segment without a
        force law or a valid load-cell sample stops the program instead (home, in position control). ``defer``:
        called on the hot path (the entry cycle), its events are told on the next rare path."""
        tell = self._defer if defer else self.event
        ref = self.ref
        if ref is None or self.phase not in (Phase.RUN, Phase.HOLD):
            return
        s = ref.program_time(t)
        to_force = ref.mode_at(s + 1e-9) == "force"  # at the change (a rounding before it counts as at it)
        if to_force == self.force:
            return
        p = ref.progress(t)
        where = f"segment {p.index + 1} of {p.count} ({p.name})"
        if to_force:
            cell = self.load_cell
            if self.force_law is None or cell is None or not (cell.has_sample and cell.age_ns <= self.sup.stale_ns
                                                               and cell.sensor == 0):  # fmt: skip
                why = "no force law" if self.force_law is None else "no valid load-cell sample (SENSOR_FORCE)"
                tell("program", f"{where} is a force segment and there is {why}: stopping, going home",
                     state="STOPPING")  # fmt: skip
                self.stop(None, t, f"{where}: {why}")
                return
            value = f = cell.f
            y, p_l = self.position.y, self.pressure.p1 - self.pressure.p2
            self._to_force(y, p_l, f, self.sup.last_u if u0 is None else u0)
            said = f"force control from the measured {f:+.1f} N"
        else:
            value = self._to_position(u0)
            said = f"position control from the measured {value * 1e3:+.3f} mm"
        new, root = ref.enter_mode(t, value)
        if self.phase is Phase.HOLD:
            new = new.hold_at(t)
        self.entry_y = math.nan  # the change is bumpless by itself: no soft start from here on
        self.ref = new
        self._count(root)  # the compiled program counts on: the new reference's tail plays it
        self._swap(new, self._next_check(t) if self.phase is Phase.RUN else self._mode_deadline(t))
        tell("mode", f"{where}: {said}", mode="force" if to_force else "position", segment=p.index + 1,
             measured=value)  # fmt: skip

    def _defer(self, kind: str, reason: str, **fields: Any) -> None:
        """An event said on the hot path: kept, and the rare path asked for at once to tell it."""
        self._deferred.append((kind, reason, fields))
        self.due = True

    def _position_state(self, t: float) -> tuple[float, ...]:
        """The position reference's state the loop follows at ``t`` (the next cycle's time), or at the cycle before
        when ``t`` is already in a force segment (a change to it refused: the position run ended there at rest)."""
        assert self.ref is not None
        if self.ref.mode_at(self.ref.program_time(t) + 1e-9) == "force":
            t -= self.period_ns * 1e-9
        return tuple(self.reference.eval(t))

    def _to_position(self, u0: float | None = None) -> float:
        """The position law takes over from the force law at the measured position (bumpless); that position."""
        y = self.position.y
        self._hand_to_position(y, self.pressure.p1 - self.pressure.p2, self.sup.last_u if u0 is None else u0)
        return float(y)

    def _to_force(self, y: float, p_l: float, f: float, u0: float) -> None:
        """The force law takes the loop from the next cycle, reset at ``y``, ``p_l``, ``f`` and the last command."""
        assert self.force_law is not None
        self.force_law.reset(y, p_l, f, u0)
        self.force = True
        self.sup.force_control(True)

    def _hand_to_position(self, y: float, p_l: float, u0: float) -> None:
        """The position law takes the loop back from the next cycle (:meth:`Controller.take_over`)."""
        self.ctrl.take_over(y, p_l, u0)
        self.force = False
        self.sup.force_control(False)

    def _mode_deadline(self, t: float) -> float:
        """The reference time of the cycle before the one whose reference is past the next change of mode after
        ``t`` (program time runs at most at full speed: it reaches the change no sooner than that), or inf."""
        ref = self.ref
        if ref is None:
            return math.inf
        s = ref.program_time(t)
        mark = ref.next_mode_mark(s + 1e-9)
        if not math.isfinite(mark):
            return math.inf
        lo = t + (mark - s)
        if ref.program_time(lo) < mark - 1e-12:  # held, or braking or resuming: find when it gets there
            hi = lo
            for _ in range(64):
                hi = t + 2.0 * (hi - t) + 1.0
                if ref.program_time(hi) >= mark - 1e-12:
                    break
            else:
                return math.inf  # frozen: it never gets there (a resume looks again)
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                if ref.program_time(mid) >= mark - 1e-12:
                    hi = mid
                else:
                    lo = mid
            lo = hi
        return lo - self.period_ns * 1e-9

    # -- the program's progress ---------------------------------------------------------------------------------
    def finished(self, t: float) -> float | None:
        """None if the reference has ended at ``t``, else when to ask again."""
        if self.ref is None or self.ref.done(t):
            return None
        return self._next_check(t)

    def _next_check(self, t: float) -> float:
        """When to ask again: at the next segment boundary or the end, in program time from ``t``."""
        assert self.ref is not None
        s = self.ref.program_time(t)
        nxt = self.ref.next_mark(s) if self.phase is Phase.RUN else self.ref.duration
        later = t + max(RECHECK_S, nxt - s)
        return min(later, self._mode_deadline(t)) if self.modal else later

    def new_segment(self, t: float) -> dict[str, object] | None:
        """The program's progress if a top-level segment began since the last call (for an event), else None."""
        if self.ref is None or self.phase is not Phase.RUN:
            return None
        p = self.ref.progress(t).as_dict()
        if p["segment"] == self._segment:
            return None
        self._segment = p["segment"]
        p["segment_name"] = p.pop("name")
        return p

    def _idle(self) -> None:
        self.modal = False
        self._count(None)
        self.phase = Phase.IDLE
        self.program = self.ref = None
        self.watch = None

    def dropped(self) -> None:
        """Out of ACTIVE (a fault, a stop): the program is over."""
        self._idle()

    def progress(self, t: float) -> dict[str, object]:
        """Program progress for status and events."""
        out: dict[str, Any] = {"phase": self.phase.value, "armed": self.armed.name if self.armed else ""}
        if self.program is not None and self.ref is not None:
            p = self.ref.progress(t).as_dict()
            p["segment_name"] = p.pop("name")
            out.update(name=self.program.name, elapsed_s=round(self.ref.program_time(t), 3), **p)
            watched = self.cyclic.status()
            if watched is not None:
                out["cyclic"] = watched
        out["counters"] = self.counters()
        return out

    # -- the test's counters (rare path; the loop's share is in follow) ----------------------------------------
    def _count(self, ref: ProgramReference | None) -> None:
        """Count on ``ref`` from the next cycle on (None: the program is over; its counters are kept)."""
        if ref is None and self._counting is not None:
            self._final = self.counters()
            self._counting = None
            self.segment = self.cycle_count = 0
        elif ref is not None and self._counting is None:  # a program begins: its count until its first cycle
            self._final = {}
            first = ref.counts
            self.cycle_count, self.segment = first.before[0], first.seg[0]
        elif ref is not None and self._counting is not None and ref.pieces is self._counting.pieces:
            ref._i, ref._s = self._counting._i, self._counting._s  # a hold or resume: where the count is, until eval
        self.counted = ref
        if ref is not None:
            self._counting = ref

    def counters(self) -> dict[str, object]:
        """The test's counters: total cycles (over its resumed runs), programmed, per segment and per block
        play; while a program runs, at the last cycle; after, as its run ended (empty before any)."""
        c = self._counting
        if c is None:
            return dict(self._final)
        out = c.counts.summary(c._i, self.cycle_count)
        out["per_segment"] = c.counts.per_segment(self.cycle_count)[:PER_SEGMENT_SHOWN]
        test = self.program.test if self.program is not None else None
        if test is not None:
            out.update(test_id=test.test_id, run=test.run)
        return out


def _counted(ref: ProgramReference) -> ProgramReference:
    """What counts the test's cycles while ``ref`` plays: the program it plays on from, after a change of mode
    (its tail evaluates that program, whose cursor the loop reads), else ``ref`` itself."""
    last = ref.pieces[-1]
    return last.ref if isinstance(last, _Tail) else ref  # type: ignore[attr-defined]


def _outside(lo: float, hi: float, y: float) -> float:
    """How far ``y`` is outside ``[lo, hi]`` (0 inside)."""
    return max(lo - y, y - hi, 0.0)


_OP_STATES = {Phase.HOLD: OpState.HELD, Phase.HOME: OpState.STOPPING, Phase.HOLDING: OpState.HOLDING}


def _nothing(*_args: Any, **_fields: Any) -> None:
    """No one is told (a motion without listeners)."""
