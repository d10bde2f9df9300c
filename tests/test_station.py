"""The station end to end on the simulated clock: the daemon sequences the emulated power unit with the loop
closed (HOLDING where the cylinder is), a program from HOLDING and back, the way down in order, the e-stop chain
and the guard (configs/station.toml's [hydraulics] and [interlocks] on configs/scenarios/station.toml)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from drivers.states import HpuState
from hild.daemon.commands import Command, Mailbox, OpState
from hild.daemon.hydraulics import Hyd
from hild.daemon.loop import Daemon
from hild.daemon.operation import ProgramRun
from hild.model.reference import follow
from hild.model.scenario import FaultSpec
from hild.model.trajectories import Sine
from tests.daemon_support import operator_says, run_sim, sim_config

pytestmark = pytest.mark.xdist_group("station")

#: A plan that waits longer than this on the simulated clock is stuck: the run stops and the test says where
MAX_CYCLES = 200_000

SHORT = ProgramRun(
    "sine-short",
    follow(Sine(0.005, 1.0), name="sine-short", home=0.0, stop_velocity=0.02, acceleration=0.5, duration=2.0),
)


def station(**sections: dict[str, Any]) -> Any:
    base: dict[str, dict[str, Any]] = {
        "loop": {"duration": 0.0},
        "reference": {"autostart": False, "soft_start": 0.3},
        "hydraulics": {"mode": "managed", "low_dwell": 0.2, "transition_timeout": 3.0},
        "interlocks": {"estop": True, "guard": "hold"},
        "sim": {"scenario": "station"},
    }
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return sim_config(**base)


@dataclass
class Log:
    """Per cycle, from the hook before each cycle: what the last cycle read and sent."""

    op: list[str] = field(default_factory=list)
    hyd: list[Hyd] = field(default_factory=list)
    level: list[int] = field(default_factory=list)
    estop: list[int] = field(default_factory=list)
    io_age_ns: list[int] = field(default_factory=list)
    replies: dict[str, Any] = field(default_factory=dict)

    def see(self, d: Daemon) -> int:
        n = d.ring.written  # the cycle about to run; the lists hold the cycles before it
        if n:
            self.op.append(d.op_state().value)
            self.hyd.append(d.hydraulics.state)
            level = d.driver.hydraulics_level
            self.level.append(-1 if level is None else int(level))
            self.estop.append(int(d.driver.measurement.rig_io.estop_closed))
            self.io_age_ns.append(int(d.driver.measurement.rig_io.age_ns))
        return n


class Plan:
    """Commands by condition: each (name, when(daemon, log) -> bool, command, argument) fires once, in order."""

    def __init__(self, steps: list[tuple[str, Any, Command, Any]], log: Log) -> None:
        self.steps, self.log, self.i, self.mark = steps, log, 0, 0

    def __call__(self, d: Daemon, _now: int) -> None:
        n = self.log.see(d)
        if self.i >= len(self.steps) or n > MAX_CYCLES:  # done, or stuck: the test's asserts say which
            d.request_stop()
            return
        name, when, cmd, arg = self.steps[self.i]
        if when(d, self.log, n - self.mark):
            self.log.replies[name] = operator_says(d, cmd, arg)
            self.i += 1
            self.mark = n


def state_for(op: OpState, cycles: int) -> Any:
    return lambda d, log, since: d.op_state() is op and since >= cycles and log.op[-cycles:] == [op.value] * cycles


def test_hydraulics_on_holds_closed_first_then_low_then_high_and_a_program_comes_back_to_holding() -> None:
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("start", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 800, Command.START, SHORT),
            ("off", lambda d, lg, s: d.op_state() is OpState.HOLDING and s > 3500, Command.HYDRAULICS, "off"),
            ("end", state_for(OpState.READY, 100), Command.STATUS, None),
        ],
        log,
    )
    run = run_sim(station(), on_cycle=plan, mailbox=Mailbox(), spy=True)
    assert plan.i == 4, (plan.i, log.op[-1], log.hyd[-1])
    assert all(r.reply is not None and r.reply.accepted for r in log.replies.values()), log.replies
    rows, level = run.rows, np.array(log.level)
    enabled = np.flatnonzero(rows["enable"][: len(level)] > 0)
    asked = np.flatnonzero(level > 0)
    # no pressure before the loop holds: the first request above off goes out with the first controlled cycle,
    # after its enabled command is on the bus (the hydraulics step follows the write), never before
    assert enabled.size and asked.size and asked[0] >= enabled[0]
    low, high = np.flatnonzero(level == 1)[0], np.flatnonzero(level == 2)[0]
    hyd = log.hyd
    low_reached = hyd.index(Hyd.LOW)
    assert low < low_reached < high and high - low_reached >= 200  # the 0.2 s dwell at low, reported low
    # one READY -> ACTIVE for the whole day: the program's end came back to HOLDING, not READY
    tos = [(e["from"], e["to"]) for e in run.report.events]
    assert tos[:3] == [("INIT", "READY"), ("READY", "ACTIVE"), ("ACTIVE", "READY")], tos
    assert run.report.events[2]["reason"] == "hydraulics off"
    ops = log.op
    first_run = ops.index("RUNNING")
    back = ops.index("HOLDING", first_run)
    assert "READY" not in ops[first_run:back] and "STOPPING" in ops[first_run:back]
    # bumpless: the command's largest step at the start within twice its largest step while holding
    u = rows["u"]
    hold_steps = np.abs(np.diff(u[first_run - 600 : first_run - 1]))
    start_steps = np.abs(np.diff(u[first_run - 1 : first_run + 50]))
    assert start_steps.max() <= 2.0 * hold_steps.max(), (start_steps.max(), hold_steps.max())
    # down in order: high -> low (the dwell) -> off, the loop closed until the unit said off; then READY, null
    off_at = ops.index("READY", back)
    assert list(dict.fromkeys(level[back:off_at + 1])) == [2, 1, 0]
    unit_off = hyd.index(Hyd.OFF, back)
    assert hyd[unit_off - 1] is Hyd.TO_OFF and unit_off < off_at and set(ops[back:unit_off]) == {"HOLDING"}
    assert run.commands[-1] == (0.0, 0, 0) and run.emulator.power_unit.state == HpuState.OFF


def test_holding_under_load_drifts_less_than_50_um_in_60_s() -> None:
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("end", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 64_500, Command.STATUS, None),
        ],
        log,
    )
    # 65 000 cycles, all of them simulated: nothing here is judged on the command frames (no spy copying every
    # frame off the bus) nor on the wake-ups (a plain sleep lands on the fake clock's deadline; sleep+spin's last
    # 200 us is some 100 reads of it per cycle). The plant, the load and the 60 s are the same.
    run = run_sim(station(loop={"wait": "sleep"}), on_cycle=plan, mailbox=Mailbox(), spy=False)
    rows = run.rows
    high = log.hyd.index(Hyd.HIGH)
    start, end = high + 1000, high + 61_000  # 60 s, once the supply settled at high
    y = rows["y"]  # measured, 40 um rms noise: a 1 s mean is good to about 1.3 um
    drift = abs(y[end - 1000 : end].mean() - y[start : start + 1000].mean())
    assert drift < 50e-6, drift
    assert set(log.op[high:]) == {"HOLDING"}  # the 200 N load step at 4 s included


def test_the_estop_trips_in_the_cycle_it_is_read_with_the_valve_null_and_the_power_unit_off() -> None:
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("start", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 300, Command.START, SHORT),
            ("end", lambda d, lg, s: d.op_state() is OpState.FAULT and s > 100, Command.STATUS, None),
        ],
        log,
    )
    cfg = station()
    estop = FaultSpec(kind="estop_open", target="rig_io", at=4.0)
    run = run_sim(cfg, faults=(estop,), on_cycle=plan, mailbox=Mailbox())
    rows = run.rows
    seen = log.estop.index(0)  # the first cycle whose read saw the chain open
    assert rows["state"][seen - 1] == 2 and rows["enable"][seen - 1] == 1  # ACTIVE and enabled the cycle before
    assert rows["state"][seen] == 3 and rows["enable"][seen] == 0 and rows["u"][seen] == 0.0  # FAULT, null: that cycle
    assert log.level[seen - 1] == 2 and log.level[seen] == 0  # the power unit asked off in that cycle too
    fault = next(e for e in run.report.events if e["to"] == "FAULT")
    assert fault["fault"] == "ESTOP" and "e-stop chain is open" in fault["reason"]
    # the chain still open: a reset is taken (the table), but the trip comes back at once
    assert log.hyd[-1] is Hyd.FAULT


def test_a_stale_io_node_counts_as_the_chain_open() -> None:
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("end", lambda d, lg, s: d.op_state() is OpState.FAULT and s > 50, Command.STATUS, None),
        ],
        log,
    )
    run = run_sim(station(), faults=(FaultSpec(kind="silent", target="rig_io", at=3.0),), on_cycle=plan,
                  mailbox=Mailbox())  # fmt: skip
    fault = next(e for e in run.report.events if e["to"] == "FAULT")
    assert fault["fault"] == "ESTOP" and "not known closed" in fault["reason"]
    # in the cycle whose read first finds the newest RIG_IO frame older than io_timeout (50 ms), not later
    stale = next(i for i, age in enumerate(log.io_age_ns) if age > 50_000_000)
    assert run.rows["state"][stale - 1] == 2 and run.rows["state"][stale] == 3 and run.rows["enable"][stale] == 0


def test_an_open_guard_holds_the_program_and_refuses_a_start() -> None:
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("start", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 300, Command.START, SHORT),
            ("resume", lambda d, lg, s: d.op_state() is OpState.HELD and s > 50, Command.RESUME, None),
            ("end", lambda d, lg, s: s > 20, Command.STATUS, None),
        ],
        log,
    )
    guard = FaultSpec(kind="guard_open", target="rig_io", at=3.2)
    run = run_sim(station(), faults=(guard,), on_cycle=plan, mailbox=Mailbox())
    assert plan.i == 4
    resume = log.replies["resume"].reply
    assert not resume.accepted and resume.reason.startswith("guard: the guard is open (RIG_IO IO_Guard = 0)")
    held = log.op.index("HELD")
    assert "RUNNING" in log.op[:held] and run.report.fault == "NONE"


def test_an_open_guard_holds_the_program_from_where_it_is_without_a_step() -> None:
    """The guard opens long after the last operator request: the hold brakes from the reference's state at that
    cycle (along the path), not from the time of that request (which would step the reference back)."""
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("start", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 300, Command.START, SHORT),
            ("end", state_for(OpState.HELD, 400), Command.STATUS, None),
        ],
        log,
    )
    guard = FaultSpec(kind="guard_open", target="rig_io", at=3.2)
    run = run_sim(station(), faults=(guard,), on_cycle=plan, mailbox=Mailbox())
    assert plan.i == 3, (plan.i, log.op[-1])
    first_run, held = log.op.index("RUNNING"), log.op.index("HELD")
    assert held - first_run > 500  # held some 0.5 s after the start: the request's time is long past
    yd, u = run.rows["yd"], run.rows["u"]
    running = np.abs(np.diff(yd[first_run + 1 : held])).max()
    holding = np.abs(np.diff(yd[held - 1 : held + 300])).max()
    assert holding <= running * 1.01, (holding, running)  # a brake slows the reference, it never jumps it
    u_running = np.abs(np.diff(u[first_run + 1 : held])).max()
    assert np.abs(np.diff(u[held - 1 : held + 300])).max() <= 2.0 * u_running


def test_hild_ctl_status_shows_the_hydraulics_and_an_open_interlock() -> None:
    from hild.cli.ctl import format_status

    reply = {
        "state": "HOLDING",
        "status": {
            "rig": "station",
            "hydraulics": {"mode": "managed", "state": "HIGH", "level": 2, "fault": ""},
            "interlock": {"level": "GUARD_OPEN", "reason": "the guard is open (RIG_IO IO_Guard = 0)"},
        },
    }
    text = format_status(reply)
    assert "  hydraulics HIGH (managed)" in text
    assert "  interlock GUARD_OPEN: the guard is open (RIG_IO IO_Guard = 0)" in text
    reply["status"]["hydraulics"] = {"mode": "always", "state": "HIGH"}
    reply["status"]["interlock"] = {"level": "NONE", "reason": ""}
    assert "hydraulics" not in format_status(reply) and "interlock" not in format_status(reply)


def test_a_stop_with_the_pressure_up_takes_it_down_in_order_first_and_a_second_stop_stops_at_once() -> None:
    log = Log()
    stops: list[int] = []

    def plan(d: Daemon, now: int) -> None:
        n = log.see(d)
        if n == 50:
            operator_says(d, Command.HYDRAULICS, "on")
        if d.hydraulics.state is Hyd.HIGH and not stops:
            stops.append(n)
            d.request_stop()  # SIGTERM: the pressure first

    run = run_sim(station(), on_cycle=plan, mailbox=Mailbox(), spy=True)
    level = log.level[stops[0]:]
    assert list(dict.fromkeys(level)) == [2, 1, 0]  # high -> low (the dwell) -> off, in order
    enabled = run.rows["enable"][stops[0] : stops[0] + len(level)]
    assert enabled[: level.index(0)].all()  # the loop held closed while the pressure went down
    assert [e["to"] for e in run.report.events][-1] == "STOPPED" and run.commands[-1] == (0.0, 0, 0)
    assert run.report.stop_cause == "stop requested" and run.emulator.power_unit.state == HpuState.OFF

    twice: list[int] = []

    def impatient(d: Daemon, now: int) -> None:
        n = log.see(d)
        if n == 50:
            operator_says(d, Command.HYDRAULICS, "on")
        if (not twice and d.hydraulics.state is Hyd.HIGH) or (len(twice) == 1 and n == twice[0] + 5):
            twice.append(n)
            d.request_stop()

    log = Log()
    run = run_sim(station(), on_cycle=impatient, mailbox=Mailbox(), spy=True)
    assert len(twice) == 2 and len(log.level) < twice[1] + 10  # the second stop ended the run at once
    assert run.commands[-1] == (0.0, 0, 0)


def _stop_mid_program(
    log: Log, marks: dict[str, Any], after: int, then: Callable[[Daemon, int], None] | None = None
) -> Callable[[Daemon, int], None]:
    """A cycle hook: the hydraulics on at cycle 50, SHORT started once at high pressure, a stop (SIGTERM's
    request_stop) ``after`` cycles into it; the cycles of both in ``marks``; ``then(daemon, cycle)`` each cycle."""

    def plan(d: Daemon, now: int) -> None:
        n = log.see(d)
        if n == 50:
            operator_says(d, Command.HYDRAULICS, "on")
        if d.hydraulics.state is Hyd.HIGH and "start" not in marks and n > 400:
            marks["start"] = n
            operator_says(d, Command.START, SHORT)
        if "start" in marks and "stop" not in marks and n == marks["start"] + after:
            marks["stop"] = n
            d.request_stop()
        if then is not None:
            then(d, n)

    return plan


def test_a_stop_while_a_program_runs_holds_it_where_it_is_while_the_pressure_goes_down() -> None:
    """SIGTERM (request_stop) mid-program with the pressure up: the program holds from the reference's state at
    that cycle (a brake along the path, no step), whenever the rare path last ran."""
    log = Log()
    marks: dict[str, Any] = {}
    run = run_sim(station(), on_cycle=_stop_mid_program(log, marks, 733), mailbox=Mailbox())
    assert run.report.stop_cause == "stop requested" and run.emulator.power_unit.state == HpuState.OFF
    ops, yd, u = log.op, run.rows["yd"], run.rows["u"]
    first_run, stop = ops.index("RUNNING"), marks["stop"]
    assert ops[stop - 1] == "RUNNING" and ops[stop] == "HELD"
    running = np.abs(np.diff(yd[first_run + 1 : stop])).max()
    braking = np.abs(np.diff(yd[stop - 1 : stop + 200])).max()
    assert braking <= running * 1.01, (braking, running)  # a brake slows the reference, it never jumps it
    assert np.abs(np.diff(u[stop - 1 : stop + 200])).max() <= 2.0 * np.abs(np.diff(u[first_run + 1 : stop])).max()


def test_a_program_starts_only_at_high_pressure_and_not_at_low() -> None:
    """``hydraulics low`` is the specimen's installation (holding, jog): a ``start`` there is refused naming the
    pressure; after ``hydraulics high`` it is taken."""
    log = Log()
    plan = Plan(
        [
            ("low", state_for(OpState.READY, 50), Command.HYDRAULICS, "low"),
            ("start", lambda d, lg, s: d.hydraulics.state is Hyd.LOW and s > 600, Command.START, SHORT),
            ("high", lambda d, lg, s: s > 20, Command.HYDRAULICS, "high"),
            ("again", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 100, Command.START, SHORT),
            ("end", lambda d, lg, s: s > 200, Command.STATUS, None),
        ],
        log,
    )
    run_sim(station(), on_cycle=plan, mailbox=Mailbox())
    start = log.replies["start"].reply
    assert start is not None and not start.accepted, start
    assert "hydraulics LOW" in start.reason and "high pressure" in start.reason, start.reason
    assert plan.i == 5, (plan.i, log.op[-1], log.hyd[-1])
    again = log.replies["again"].reply
    assert again is not None and again.accepted, again
    assert "RUNNING" not in log.op[: log.op.index("HOLDING") + 600 + 20] and "RUNNING" in log.op


def test_a_held_program_does_not_resume_while_a_stop_takes_the_pressure_down() -> None:
    """A stop with the pressure up holds the program and takes the pressure down in order; a ``resume`` then
    would play the program on a falling supply: refused, and the program stays held until the unit is off."""
    log = Log()
    marks: dict[str, Any] = {}

    def resume_after(d: Daemon, n: int) -> None:
        if "stop" in marks and "resume" not in marks and n == marks["stop"] + 100:
            marks["resume"] = operator_says(d, Command.RESUME)

    run_sim(station(), on_cycle=_stop_mid_program(log, marks, 500, then=resume_after), mailbox=Mailbox())
    resume = marks["resume"].reply
    assert resume is not None and not resume.accepted, resume
    assert "hydraulics TO_OFF" in resume.reason, resume.reason
    assert "RUNNING" not in log.op[marks["stop"] :]


def test_a_trip_on_the_way_up_leaves_the_pressure_low_with_the_loop_open() -> None:
    """An abort (valve null, latched) during the dwell at low: the loop is open, so the sequence does not go on
    to ask for high pressure (the pressure is left as it was); a reset and HOLDING take it on to high."""
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("abort", lambda d, lg, s: d.hydraulics.state is Hyd.LOW, Command.ABORT, None),
            ("reset", lambda d, lg, s: s > 1500, Command.RESET, None),
            ("end", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 100, Command.STATUS, None),
        ],
        log,
    )
    run_sim(station(), on_cycle=plan, mailbox=Mailbox())
    fault = log.op.index("FAULT")
    latched = fault + log.op[fault:].index("INIT") if "INIT" in log.op[fault:] else len(log.op)
    assert latched - fault > 1400  # latched for the 1.5 s
    assert set(log.level[fault:latched]) == {1}, sorted(set(log.level[fault:latched]))  # low: never high meanwhile
    assert plan.i == 4, (plan.i, log.op[-1], log.hyd[-1])
    assert log.op[log.hyd.index(Hyd.TO_HIGH, latched)] == "HOLDING"  # on to high with the loop closed again


def test_a_start_the_estop_trips_before_it_is_taken_does_not_start_after_the_reset() -> None:
    """``start`` taken on the rare path of the cycle before the one that reads the e-stop chain open: the trip
    comes first; after the chain is closed and the fault reset, the daemon is READY, the valve null, and it
    stays there (a reset leads to READY, never into motion)."""
    estop = FaultSpec(kind="estop_open", target="rig_io", at=1.0, duration=0.2)
    cfg = {"hydraulics": {"mode": "always"}}
    log = Log()

    def find(d: Daemon, _now: int) -> None:
        if log.see(d) > 1500:
            d.request_stop()

    run_sim(station(**cfg), faults=(estop,), on_cycle=find, mailbox=Mailbox())
    seen = log.estop.index(0)  # the first cycle whose read sees the chain open (the same on every run)
    log, sent = Log(), {}

    def plan(d: Daemon, _now: int) -> None:
        n = log.see(d)
        if n == seen - 1:
            sent["start"] = operator_says(d, Command.START)
        elif n == seen + 600:
            sent["reset"] = operator_says(d, Command.RESET)
        elif n > seen + 1600:
            d.request_stop()

    run = run_sim(station(**cfg), faults=(estop,), on_cycle=plan, mailbox=Mailbox())
    assert sent["start"].reply is not None and sent["start"].reply.accepted  # taken, then the trip came first
    assert sent["reset"].reply is not None and sent["reset"].reply.accepted
    tos = [(e["from"], e["to"]) for e in run.report.events]
    assert tos == [("INIT", "READY"), ("READY", "FAULT"), ("FAULT", "INIT"), ("INIT", "READY"), ("READY", "STOPPED")]
    assert not run.rows["enable"][: len(log.op)].any() and set(log.op[seen + 700 :]) == {"READY"}


def test_a_start_while_a_jog_moves_the_setpoint_is_refused_and_one_after_it_makes_no_step() -> None:
    """A program starts from HOLDING at the setpoint at rest: while a jog is still on its way there, a ``start``
    would step the reference to the jog's end in one cycle; it is refused naming the jog, and taken after it."""
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("jog", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 300, Command.JOG, 0.0025),
            ("early", lambda d, lg, s: s > 20, Command.START, SHORT),
            ("start", lambda d, lg, s: s > 600, Command.START, SHORT),
            ("end", lambda d, lg, s: s > 400, Command.STATUS, None),
        ],
        log,
    )
    run = run_sim(station(), on_cycle=plan, mailbox=Mailbox())
    early = log.replies["early"].reply
    assert early is not None and not early.accepted, early
    assert "a jog is under way" in early.reason and "+2.478 mm" in early.reason, early.reason
    assert plan.i == 5 and log.replies["start"].reply.accepted, log.replies
    first_run = log.op.index("RUNNING")
    steps = np.abs(np.diff(run.rows["yd"][first_run - 700 : first_run + 50]))
    assert steps.max() < 5e-5, steps.max()  # the jog's 10 mm/s is 10 um a cycle; no step at the start


def test_after_an_estop_a_reset_clears_the_power_units_fault_and_hydraulics_come_on_again() -> None:
    log = Log()
    plan = Plan(
        [
            ("on", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("refused", lambda d, lg, s: d.op_state() is OpState.FAULT and s > 10, Command.HYDRAULICS, "on"),
            ("reset", lambda d, lg, s: d.driver.measurement.rig_io.estop_closed == 1 and s > 10, Command.RESET, None),
            ("again", state_for(OpState.READY, 50), Command.HYDRAULICS, "on"),
            ("end", lambda d, lg, s: d.hydraulics.state is Hyd.HIGH and s > 10, Command.STATUS, None),
        ],
        log,
    )
    estop = FaultSpec(kind="estop_open", target="rig_io", at=2.5, duration=0.5)  # released again at 3 s
    run = run_sim(station(), faults=(estop,), on_cycle=plan, mailbox=Mailbox())
    assert plan.i == 5, (plan.i, log.op[-1], log.hyd[-1])
    refused = log.replies["refused"].reply
    assert not refused.accepted and refused.reason.startswith("a fault is latched: only hydraulics off")
    assert log.replies["reset"].reply.accepted and log.replies["again"].reply.accepted
    assert [e["fault"] for e in run.report.events if e["to"] == "FAULT"] == ["ESTOP"]
    fault_at = log.hyd.index(Hyd.FAULT)
    after = log.hyd[fault_at:]
    assert Hyd.LOW in after and Hyd.HIGH in after  # up again, through low, after the reset
    assert run.emulator.power_unit.state in (HpuState.STOPPING, HpuState.OFF)  # and off on the way out


def test_a_managed_autostart_switches_the_hydraulics_on_holding_and_starts_its_program_at_high_pressure() -> None:
    """``[reference] autostart`` with the daemon's own power unit (``hild sim --config station`` with autostart):
    at the first READY the hydraulics come on through low with the loop holding, and the program starts once
    the pressure is high, from HOLDING, without a step in the command; no operator command at all."""
    log = Log()
    plan = Plan([("end", lambda d, lg, s: "RUNNING" in lg.op[:-3000], Command.STATUS, None)], log)
    run = run_sim(station(reference={"autostart": True}), on_cycle=plan, mailbox=Mailbox(), armed=SHORT)
    assert plan.i == 1, (log.op[-1:], log.hyd[-1:])
    ops, hyd = log.op, log.hyd
    first_run = ops.index("RUNNING")
    assert hyd[first_run] is Hyd.HIGH and "HOLDING" in ops[:first_run] and "READY" in ops[:first_run]
    assert hyd.index(Hyd.LOW) < hyd.index(Hyd.HIGH) <= first_run  # through low, then high, then the program
    assert set(hyd[first_run : first_run + 2500]) == {Hyd.HIGH}  # the 2 s program and its way home
    assert run.report.fault == "NONE", run.report.reason
    u = run.rows["u"]
    hold_steps = np.abs(np.diff(u[first_run - 300 : first_run - 1]))
    start_steps = np.abs(np.diff(u[first_run - 1 : first_run + 50]))
    assert start_steps.max() <= 2.0 * hold_steps.max(), (start_steps.max(), hold_steps.max())


def test_a_managed_autostart_that_would_jump_is_refused_and_leaves_the_hydraulics_off() -> None:
    """The autostart is refused as an operator's start would be (the config's reference, 8 mm from the piston,
    without a soft start would demand the jump): nothing is asked of the power unit, the daemon stays READY."""
    log = Log()
    plan = Plan([("end", state_for(OpState.READY, 2000), Command.STATUS, None)], log)
    cfg = station(reference={"autostart": True, "soft_start": 0.0, "offset": 0.008})
    run = run_sim(cfg, on_cycle=plan, mailbox=Mailbox(), spy=True)
    assert plan.i == 1
    assert set(log.hyd) == {Hyd.OFF} and set(log.level) <= {0, -1}
    assert not any(en for _, en, _ in run.commands)


def test_a_managed_autostart_plays_its_whole_program_from_holding() -> None:
    """The autostart's program starts at high pressure on the rare path with no operator request ever taken:
    it is entered at the next cycle's time, so it plays all its 2 s (5 mm sine) before it goes home."""
    log = Log()
    plan = Plan([("end", lambda d, lg, s: "RUNNING" in lg.op[:-3000], Command.STATUS, None)], log)
    run = run_sim(station(reference={"autostart": True}), on_cycle=plan, mailbox=Mailbox(), armed=SHORT)
    assert plan.i == 1, (log.op[-1:], log.hyd[-1:])
    ops = log.op
    first_run = ops.index("RUNNING")
    played = ops.index("STOPPING", first_run) - first_run
    assert played >= 1900, played  # the 2 s program (at 1 kHz), not one cycle of it
    assert np.abs(run.rows["yd"][first_run : first_run + played]).max() > 4e-3
    assert run.report.fault == "NONE", run.report.reason


def test_a_reset_is_refused_while_the_estop_chain_is_open_and_taken_once_it_is_closed() -> None:
    """A reset with the chain still open would latch ESTOP again in the next cycle: the command is refused naming
    the chain, and so is a signal's reset (said as an ignored reset); nothing is reset by either. Once the chain
    reads closed the same reset is taken, INIT then READY."""
    estop = FaultSpec(kind="estop_open", target="rig_io", at=1.0, duration=1.0)  # closed again at 2 s
    log = Log()
    signalled: dict[str, int] = {}

    def open_chain(d: Daemon, _lg: Log, s: int) -> bool:
        return d.op_state() is OpState.FAULT and d.driver.measurement.rig_io.estop_closed == 0 and s > 50

    events: list[dict[str, Any]] = []

    def signal_reset(d: Daemon, _lg: Log, s: int) -> bool:  # what SIGUSR1 does, once, while the chain is open
        if s > 20 and not signalled:
            d.operator.listeners.append(events.append)
            d.signals.reset = True
            signalled["at"] = len(log.op)
        return s > 100

    plan = Plan(
        [
            ("early", open_chain, Command.RESET, None),
            ("after-signal", signal_reset, Command.STATUS, None),
            ("closed", lambda d, lg, s: d.driver.measurement.rig_io.estop_closed == 1 and s > 10, Command.RESET, None),
            ("end", state_for(OpState.READY, 50), Command.STATUS, None),
        ],
        log,
    )
    run = run_sim(station(hydraulics={"mode": "always"}), faults=(estop,), on_cycle=plan, mailbox=Mailbox())
    assert plan.i == 4, (plan.i, log.op[-1:])
    early = log.replies["early"].reply
    assert early is not None and not early.accepted, early
    assert early.reason == "e-stop: the e-stop chain is open (RIG_IO IO_EStop = 0): close the chain first, then reset"
    assert early.state == "FAULT" and log.replies["after-signal"].reply.state == "FAULT"  # neither reset a thing
    assert set(log.op[signalled["at"] : signalled["at"] + 50]) == {"FAULT"}
    assert [e["reason"] for e in events if e["event"] == "reset_ignored"] == [
        "fault reset ignored: e-stop: the e-stop chain is open (RIG_IO IO_EStop = 0): close the chain first, then "
        "reset (state FAULT)"
    ], events
    assert log.replies["closed"].reply.accepted, log.replies["closed"].reply
    tos = [(e["from"], e["to"]) for e in run.report.events]
    assert tos == [("INIT", "READY"), ("READY", "FAULT"), ("FAULT", "INIT"), ("INIT", "READY"), ("READY", "STOPPED")]


def test_a_jog_is_refused_on_the_way_up_and_taken_at_low_pressure() -> None:
    """The loop holds closed from CLOSING on, but the supply is there only at low or high pressure: a jog on the
    way up (TO_LOW) is refused naming the power unit's state; at LOW the same jog is taken."""
    log = Log()
    plan = Plan(
        [
            ("low", state_for(OpState.READY, 50), Command.HYDRAULICS, "low"),
            ("early", lambda d, lg, s: d.hydraulics.state is Hyd.TO_LOW, Command.JOG, 0.001),
            ("jog", lambda d, lg, s: d.hydraulics.state is Hyd.LOW and s > 10, Command.JOG, 0.001),
            ("end", lambda d, lg, s: s > 300, Command.STATUS, None),
        ],
        log,
    )
    run_sim(station(), on_cycle=plan, mailbox=Mailbox())
    assert plan.i == 4, (plan.i, log.op[-1:], log.hyd[-1:])
    early = log.replies["early"].reply
    assert early is not None and not early.accepted, early
    assert early.reason == "hydraulics TO_LOW: a jog moves at low or high pressure, not on the way up or down"
    assert log.replies["jog"].reply.accepted, log.replies["jog"].reply
