"""The safety supervisor: lifecycle states, trips, command limits. Pure: time and inputs are passed in.

States (explicit transitions, each with a reason)::

    INIT --(bus up, sensors fresh and valid for ready_cycles, amplifier status seen)--> READY
    READY --(start requested / autostart)--> ACTIVE        (controller reset, soft start from the measured y)
    ACTIVE --(back to standby: a program stopped at home)--> READY    (valve null, enable off)
    any --(trip)--> FAULT (latched: valve null, enable off) --(explicit reset)--> INIT
    any --(stop)--> STOPPED                                (a latched fault keeps its code and reason)

Trips: stale or invalid sensor samples beyond ``stale_cycles``; E2E errors beyond ``e2e_errors`` within
``e2e_window`` cycles; position and pressure limits; a command that stays at its limit; following error; a
non-finite controller output; bus-off or error-passive; an overrun streak; the valve amplifier reporting its own
watchdog or a fault, or its status going stale; failed command sends; a receive drain that stops at its bound
for ``truncated_cycles`` in a row (a flooded queue: the samples behind the flood are old); position or pressure
samples the driver rejected as implausible (a jump the plant cannot make, or not a number) in
``implausible_cycles`` cycles in a row; a pressure that is not a number. Outside ACTIVE the command is always null
with enable off. Nothing here reads a clock, logs or does IO: transitions are queued as :class:`Event` for the
loop to publish after it has sent the cycle's command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from drivers.base import Measurement
from drivers.states import AmpState, BusState
from drivers.states import HildState as State
from hild.daemon.config import SafetyConfig

__all__ = ["AmpState", "BusState", "Event", "Fault", "State", "Supervisor"]

# The members the per-cycle checks compare with, bound once: reading one off its enum class goes through the
# metaclass's __getattr__ hook (~100 ns a read on CPython 3.11), a module global costs ~15 ns.
_STOPPED, _FAULT, _INIT, _READY, _ACTIVE = State.STOPPED, State.FAULT, State.INIT, State.READY, State.ACTIVE
_BUS_OFF, _ERROR_PASSIVE = BusState.BUS_OFF, BusState.ERROR_PASSIVE
_AMP_FAULT, _AMP_WATCHDOG, _AMP_ENABLED = AmpState.FAULT, AmpState.WATCHDOG_LATCHED, AmpState.ENABLED


#: How far past the actuator's position (outward) the bound of a limit recovery lies [m]: noise and a load
#: step's transient while holding stay inside it; a move outward beyond it trips again.
RECOVERY_MARGIN = 1e-3


class Fault(IntEnum):
    """Fault codes (sent in the heartbeat frame and the telemetry rows)."""

    NONE = 0
    POSITION_STALE = 1
    PRESSURE_STALE = 2
    SENSOR_FAULT = 3
    E2E_ERRORS = 4
    POSITION_LIMIT = 5
    PRESSURE_LIMIT = 6
    COMMAND_SATURATED = 7
    FOLLOWING_ERROR = 8
    NONFINITE_OUTPUT = 9
    BUS_OFF = 10
    BUS_ERROR_PASSIVE = 11
    OVERRUN_STREAK = 12
    AMP_WATCHDOG = 13
    AMP_FAULT = 14
    AMP_STATUS_STALE = 15
    SEND_FAILURES = 16
    AMP_NOT_ENABLED = 17
    EXCEPTION = 18
    LATCHED_BEFORE_START = 19
    OPERATOR_ABORT = 20
    UNCLEAN_EXIT = 21
    RX_BACKLOG = 22
    IMPLAUSIBLE_SAMPLE = 23
    RECORD_WRITE_FAILED = 24
    DETECTOR_INTERLOCK = 25  # a [[detectors]] entry with action interlock tripped (hild.daemon.detectors)
    DETECTOR_HYDRAULICS_OFF = 26  # one with action hydraulics_off: the interlock, and the power unit asked off
    ESTOP = 27  # the e-stop chain open, or not known closed ([interlocks] estop: hild.daemon.interlocks)
    HYDRAULICS = 28  # the power unit failed, went stale, lost pressure or timed out (hild.daemon.hydraulics)
    FORCE_LIMIT = 29  # the load cell read beyond [safety] force_max (any state, once it has read)
    FORCE_STALE = 30  # force control without a fresh valid load-cell sample


@dataclass(frozen=True)
class Event:
    """A state change or a fault, with why and when (the loop's clock, ns)."""

    time_ns: int
    state: State
    previous: State
    fault: Fault
    reason: str


class Supervisor:
    """One instance per run. Call :meth:`check` once per cycle before control, :meth:`shape` on the command."""

    def __init__(self, limits: SafetyConfig, period_s: float, overrun_streak_trip: int) -> None:
        self.limits = limits.plain()  # read every cycle: a slotted copy (hild.configcore.Section.plain)
        self.period_s = period_s
        self.period_ns = round(period_s * 1e9)
        self.stale_ns = limits.stale_cycles * self.period_ns
        self.amp_timeout_ns = int(limits.amp_status_timeout * 1e9)
        self.overrun_streak_trip = overrun_streak_trip
        # Cycles after entering ACTIVE during which the amplifier may still report its old state: the re-arm
        # request travels out and its status comes back at the status rate, within amp_status_timeout.
        self.arm_window_s = limits.amp_status_timeout
        self.arm_cycles = max(1, math.ceil(self.arm_window_s / period_s - 1e-9))
        self._e2e_ring = [0] * limits.e2e_window
        self.events: list[Event] = []
        self.reset_counters()
        self.state = State.INIT
        self.fault = Fault.NONE
        self.reason = ""
        self.start_requested = False
        self.stop_requested = False
        self.stop_reason = ""
        self.reset_requested = False
        self.standby_requested = ""
        #: limit recovery (LinuxCNC's limit override): after a reset that asked for it, READY and ACTIVE may be
        #: outside the position limits, the bound ratcheting in behind the actuator as it comes back, until it is
        #: inside them again; the position check reads these bounds (the limits themselves otherwise)
        self.recovering = False
        self._recover_next = False
        self.pos_lo = self.limits.position_min
        self.pos_hi = self.limits.position_max
        #: the loop controls the force (:meth:`force_control`): the following error is on the force, in N, and
        #: a stale load cell trips; the position limits and every other check hold in both modes
        self.force_mode = False
        self._fe_bound = self.limits.following_error

    def reset_counters(self) -> None:
        self._ready = 0
        self._e2e_sum = 0
        self._e2e_i = 0
        for i in range(len(self._e2e_ring)):
            self._e2e_ring[i] = 0
        self._follow = 0
        self._sat = 0
        self._send_fail = 0
        self._truncated = 0
        self._implausible = 0
        self._u_prev = 0.0
        self.active_cycles = 0
        self.just_activated = False

    # -- requests (from signal flags, never from telemetry) ----------------------------------------------------
    def request_start(self) -> None:
        self.start_requested = True

    def request_stop(self, reason: str = "stop requested") -> None:
        if not self.stop_requested:
            self.stop_requested = True
            self.stop_reason = reason

    def request_standby(self, reason: str) -> None:
        """ACTIVE -> READY at the next check (the valve null, enable off): a program that ended or stopped at
        its home. Ignored outside ACTIVE."""
        self.standby_requested = reason

    def request_reset(self, recover: bool = False) -> bool:
        """Ask to clear a latched fault; only a reset that arrives while one is latched counts (a stray one
        before a trip must not clear the trip a cycle later). Returns whether it was taken. ``recover``: the loop
        can hold where the actuator is (the hydraulics on), so a position outside the limits after the reset is
        a limit recovery (:attr:`recovering`), not a new trip."""
        if self.state is not State.FAULT:
            return False
        self.reset_requested = True
        self._recover_next = recover
        return True

    def _recover_from(self, y: float) -> None:
        """Recovery from ``y`` outside the limits: the bounds are the limits widened to ``y`` and a margin."""
        lim = self.limits
        self.recovering = True
        self.pos_lo = min(lim.position_min, y - RECOVERY_MARGIN)
        self.pos_hi = max(lim.position_max, y + RECOVERY_MARGIN)

    def _ratchet(self, y: float) -> None:
        """In recovery: the bound follows the actuator in (never out, never inside the limit itself), and
        recovery ends once it is inside the limits by :data:`RECOVERY_MARGIN` (a hysteresis: noise or a load's
        transient at the limit does not trip it again the moment it came back)."""
        lo, hi, m = self.limits.position_min, self.limits.position_max, RECOVERY_MARGIN
        if lo + m <= y <= hi - m:
            self.recovering = False
            self.pos_lo, self.pos_hi = lo, hi
        elif y > hi - m:
            self.pos_hi = min(self.pos_hi, max(hi, y + m))
        elif y < lo + m:
            self.pos_lo = max(self.pos_lo, min(lo, y - m))

    def force_control(self, on: bool) -> None:
        """Supervise force control (``on``) or position control from the next cycle: which quantity the
        following error is of, and its bound (``force_following_error`` N or ``following_error`` m)."""
        self.force_mode = on
        self._fe_bound = self.limits.force_following_error if on else self.limits.following_error
        self._follow = 0

    # -- transitions -------------------------------------------------------------------------------------------
    def _go(self, state: State, now_ns: int, reason: str, fault: Fault = Fault.NONE) -> None:
        prev = self.state
        self.state = state
        if state is State.FAULT:
            self.fault = fault
            self.reason = reason
            self.start_requested = False  # a start the trip came before is void: a reset leads to READY, no further
        self.events.append(Event(now_ns, state, prev, fault, reason))

    def trip(self, fault: Fault, reason: str, now_ns: int) -> None:
        """Latch ``fault``. A trip while already in FAULT or STOPPED keeps the first reason."""
        if self.state in (State.FAULT, State.STOPPED):
            return
        self._go(State.FAULT, now_ns, reason, fault)

    def stop(self, reason: str, now_ns: int) -> None:
        """End the run: STOPPED from any state; a latched fault keeps its code and reason."""
        if self.state is not State.STOPPED:
            self._go(State.STOPPED, now_ns, reason)

    def latch_from_previous_run(self, reason: str, now_ns: int, fault: Fault = Fault.LATCHED_BEFORE_START) -> None:
        """Come up latched: a fault a previous run latched, or (``UNCLEAN_EXIT``) a run that never stopped cleanly."""
        prefix = "fault latched by a previous run: " if fault is Fault.LATCHED_BEFORE_START else ""
        self.trip(fault, prefix + reason, now_ns)

    # -- per cycle -----------------------------------------------------------------------------------------
    def check(self, now_ns: int, m: Measurement, overrun_streak: int) -> bool:
        """Run the checks of one cycle on the driver's measurement; returns True when the controller may command
        the valve (ACTIVE).

        Ages are of the newest *valid* sample (ns, on the loop's clock; a huge value when none was ever seen);
        ``m.bad`` counts frames rejected (CRC, counter, DLC, range) by this cycle's read.
        """
        lim = self.limits
        pos, pres, amp = m.position, m.pressure, m.amp
        if self.stop_requested and self.state is not _STOPPED:
            self._go(State.STOPPED, now_ns, self.stop_reason)
        st = self.state
        if st is _STOPPED:
            return False
        if self.standby_requested:
            reason, self.standby_requested = self.standby_requested, ""
            if st is _ACTIVE:
                self._go(State.READY, now_ns, reason)
                return False
        if st is _FAULT:
            if self.reset_requested:
                self.reset_requested = False
                self.fault = Fault.NONE
                self.reason = ""
                self.reset_counters()
                self.recovering = False
                self.pos_lo, self.pos_hi = lim.position_min, lim.position_max
                self._go(State.INIT, now_ns, "fault reset requested")
            return False
        # E2E errors in a sliding window of cycles.
        ring = self._e2e_ring
        i = self._e2e_i
        bad_frames = m.bad
        self._e2e_sum += bad_frames - ring[i]
        ring[i] = bad_frames
        self._e2e_i = i + 1 if i + 1 < len(ring) else 0
        if self._e2e_sum > lim.e2e_errors:
            self.trip(
                Fault.E2E_ERRORS,
                f"{self._e2e_sum} bad frames in the last {len(ring)} cycles (limit {lim.e2e_errors})",
                now_ns,
            )
            return False
        bus_state = m.bus_state
        if bus_state == _BUS_OFF:
            self.trip(Fault.BUS_OFF, "CAN controller is bus-off", now_ns)
            return False
        if bus_state == _ERROR_PASSIVE:
            self.trip(Fault.BUS_ERROR_PASSIVE, "CAN controller is error-passive", now_ns)
            return False
        if m.truncated:
            self._truncated += 1
            if self._truncated >= lim.truncated_cycles:
                self.trip(
                    Fault.RX_BACKLOG,
                    f"receive drain truncated at its frame bound for {self._truncated} cycles in a row "
                    f"(limit safety.truncated_cycles = {lim.truncated_cycles}; {m.frames} frames this read)",
                    now_ns,
                )
                return False
        else:
            self._truncated = 0
        if m.implausible:
            self._implausible += 1
            if self._implausible >= lim.implausible_cycles:
                self.trip(
                    Fault.IMPLAUSIBLE_SAMPLE,
                    f"implausible position/pressure samples rejected {self._implausible} cycles in a row "
                    f"(limit safety.implausible_cycles = {lim.implausible_cycles}; last y "
                    f"{pos.y * 1e3:+.3f} mm, P1 {pres.p1 / 1e6:.2f} MPa, P2 {pres.p2 / 1e6:.2f} MPa as held)",
                    now_ns,
                )
                return False
        else:
            self._implausible = 0
        position_age_ns = pos.age_ns
        pressure_age_ns = pres.age_ns
        amp_age_ns = amp.age_ns
        amp_state = amp.state
        sensor_fault = pos.sensor != 0 or pres.sensor != 0
        pos_fresh = position_age_ns <= self.stale_ns
        pres_fresh = pressure_age_ns <= self.stale_ns
        if st is _INIT:
            ok = pos_fresh and pres_fresh and not sensor_fault and amp_age_ns <= self.amp_timeout_ns
            ok = ok and amp_state != _AMP_FAULT
            self._ready = self._ready + 1 if ok else 0
            if self._ready >= lim.ready_cycles:
                y = pos.y_rejected if pos.implausible else pos.y
                recover, self._recover_next = self._recover_next, False
                if recover and math.isfinite(y) and not lim.position_min <= y <= lim.position_max:
                    self._recover_from(y)  # the operator brings it back inside: only that way is allowed
                elif not lim.position_min <= y <= lim.position_max:  # never READY outside the limits (a reset
                    self.trip(  # after the piston drifted): straight from INIT to the latched fault
                        Fault.POSITION_LIMIT,
                        f"position {y * 1e3:+.3f} mm outside "
                        f"[{lim.position_min * 1e3:+.3f}, {lim.position_max * 1e3:+.3f}] mm: not ready",
                        now_ns,
                    )
                    return False
                self._go(State.READY, now_ns, f"bus up, sensors fresh for {self._ready} cycles")
                st = State.READY
            else:
                return False
        # READY and ACTIVE: everything must hold.
        if not pos_fresh:
            self.trip(
                Fault.POSITION_STALE,
                f"no valid position sample for {position_age_ns / 1e6:.1f} ms "
                f"(limit {lim.stale_cycles} cycles = {self.stale_ns / 1e6:.1f} ms)",
                now_ns,
            )
            return False
        if not pres_fresh:
            self.trip(
                Fault.PRESSURE_STALE,
                f"no valid pressure sample for {pressure_age_ns / 1e6:.1f} ms "
                f"(limit {lim.stale_cycles} cycles = {self.stale_ns / 1e6:.1f} ms)",
                now_ns,
            )
            return False
        if sensor_fault:
            self.trip(Fault.SENSOR_FAULT, "a sensor reports its own fault status", now_ns)
            return False
        # A sample rejected as implausible is held in the driver, but its value is still checked against the
        # limits: a reading beyond them (or not a number) trips at once, whatever else is wrong with it.
        position = pos.y_rejected if pos.implausible else pos.y
        if self.recovering:
            self._ratchet(position)
        if not self.pos_lo <= position <= self.pos_hi:
            self.trip(
                Fault.POSITION_LIMIT,
                f"position {position * 1e3:+.3f} mm outside "
                f"[{self.pos_lo * 1e3:+.3f}, {self.pos_hi * 1e3:+.3f}] mm"
                + (" (limit recovery: only back toward the limits)" if self.recovering else ""),
                now_ns,
            )
            return False
        if pres.implausible:
            p1 = pres.p1_rejected
            p2 = pres.p2_rejected
        else:
            p1 = pres.p1
            p2 = pres.p2
        pl = p1 - p2
        pmax = lim.pressure_max
        if not (p1 <= pmax and p2 <= pmax and -pmax <= pl <= pmax):  # NaN fails every comparison
            self.trip(
                Fault.PRESSURE_LIMIT,
                f"pressure P1 {p1 / 1e6:.2f} / P2 {p2 / 1e6:.2f} / P_L {pl / 1e6:.2f} MPa beyond {pmax / 1e6:.2f} MPa",
                now_ns,
            )
            return False
        frc = m.force
        if frc.has_sample:  # a load cell on the bus: its reading is limited in every state
            f = frc.f_rejected if frc.implausible else frc.f
            fmax = lim.force_max
            if not -fmax <= f <= fmax:  # NaN fails too
                self.trip(Fault.FORCE_LIMIT, f"force {f:+.1f} N beyond +-{fmax:.1f} N (safety.force_max)", now_ns)
                return False
        if self.force_mode and not (frc.age_ns <= self.stale_ns and frc.sensor == 0):
            self.trip(
                Fault.FORCE_STALE,
                f"force control without a valid load-cell sample for {frc.age_ns / 1e6:.1f} ms (limit "
                f"{lim.stale_cycles} cycles = {self.stale_ns / 1e6:.1f} ms; sensor status {frc.sensor})",
                now_ns,
            )
            return False
        if amp_age_ns > self.amp_timeout_ns:
            self.trip(
                Fault.AMP_STATUS_STALE,
                f"no valve amplifier status for {amp_age_ns / 1e6:.1f} ms (limit {self.amp_timeout_ns / 1e6:.1f} ms)",
                now_ns,
            )
            return False
        if amp_state == _AMP_FAULT:
            self.trip(Fault.AMP_FAULT, "valve amplifier reports a fault", now_ns)
            return False
        if overrun_streak >= self.overrun_streak_trip:
            self.trip(
                Fault.OVERRUN_STREAK, f"{overrun_streak} overruns in a row (limit {self.overrun_streak_trip})", now_ns
            )
            return False
        if st is _READY:
            if not self.start_requested:
                return False
            self.start_requested = False
            self._go(State.ACTIVE, now_ns, "start requested")
            self.just_activated = True
            self.active_cycles = 0
            self._u_prev = 0.0
            return True
        # ACTIVE
        self.just_activated = False
        self.active_cycles += 1
        armed = self.active_cycles > self.arm_cycles
        if amp_state == _AMP_WATCHDOG and armed:
            self.trip(Fault.AMP_WATCHDOG, "valve amplifier latched its command watchdog", now_ns)
            return False
        if armed and amp_state != _AMP_ENABLED:
            self.trip(
                Fault.AMP_NOT_ENABLED,
                f"valve amplifier not enabled {self.arm_window_s * 1e3:.0f} ms after arming "
                f"(safety.amp_status_timeout; state {amp_state})",
                now_ns,
            )
            return False
        return True

    @property
    def last_u(self) -> float:
        """The last command :meth:`shape` let through [V] (0 outside ACTIVE's control)."""
        return self._u_prev

    @property
    def arming(self) -> bool:
        """True in the first cycles of ACTIVE, while the amplifier is asked to re-arm."""
        return self.state is State.ACTIVE and self.active_cycles <= self.arm_cycles

    def shape(self, u: float, y: float, yd: float, now_ns: int) -> float:
        """The command to send for the controller's ``u`` in ACTIVE (after :meth:`check` returned True):
        checks following error, saturation and finiteness, clamps magnitude and slew. Returns 0.0 on a trip."""
        lim = self.limits
        if not math.isfinite(u):
            self.trip(Fault.NONFINITE_OUTPUT, f"controller output {u!r}", now_ns)
            return 0.0
        if abs(y - yd) > self._fe_bound:  # y, yd: the controlled quantity (the force in force control)
            self._follow += 1
            if self._follow >= lim.following_error_cycles:
                e, b = abs(y - yd), self._fe_bound
                self.trip(
                    Fault.FOLLOWING_ERROR,
                    f"force following error {e:.1f} N above {b:.1f} N for {self._follow} cycles"
                    if self.force_mode
                    else f"following error {e * 1e3:.3f} mm above {b * 1e3:.3f} mm for {self._follow} cycles",
                    now_ns,
                )
                return 0.0
        else:
            self._follow = 0
        c = lim.command_limit
        if abs(u) >= c:
            self._sat += 1
            if self._sat >= lim.saturation_cycles:
                self.trip(Fault.COMMAND_SATURATED, f"command at its {c:.2f} V limit for {self._sat} cycles", now_ns)
                return 0.0
            u = c if u > 0 else -c
        else:
            self._sat = 0
        step = lim.command_rate_limit * self.period_s
        du = u - self._u_prev
        if du > step:
            u = self._u_prev + step
        elif du < -step:
            u = self._u_prev - step
        self._u_prev = u
        return u

    def sent(self, ok: bool, now_ns: int) -> None:
        """Report whether this cycle's command frame was queued; trips after ``send_failures`` in a row."""
        if ok:
            self._send_fail = 0
            return
        self._send_fail += 1
        if self._send_fail >= self.limits.send_failures and self.state is State.ACTIVE:
            self.trip(Fault.SEND_FAILURES, f"{self._send_fail} command frames in a row could not be sent", now_ns)

    def take_events(self) -> list[Event]:
        ev = self.events
        self.events = []
        return ev
