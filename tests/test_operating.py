"""Operating a rig through the daemon's mailbox, on the simulated clock: every cell of the command x state table
(hild.daemon.commands) sent to a running daemon in that state, accepted or refused as the table says, with its
effect; standby after start-up and after a reset; hold, resume and stop bumpless; stop ends at home in READY."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from datetime import date

import numpy as np

from hild.daemon.commands import Command, Mailbox, OpState, Request, decide
from hild.daemon.loop import Daemon
from hild.daemon.operation import ProgramRun, TestLink
from hild.model.reference import follow
from hild.model.trajectories import Sine
from tests.daemon_support import operator_says, run_sim, sim_config

PROGRAM = ProgramRun(
    "sine-5mm", follow(Sine(0.005, 1.0), name="sine-5mm", home=0.0, stop_velocity=0.02, acceleration=0.5)
)
SHORT = ProgramRun(
    "sine-short",
    follow(Sine(0.005, 1.0), name="sine-short", home=0.0, stop_velocity=0.02, acceleration=0.5, duration=1.0),
)

#: a test's rest as resume-test carries it (checked off the loop: hild.app.resume), here of the same sine
RESUMED = ProgramRun("sine-5mm", PROGRAM.reference, test=TestLink("0" * 32, run=2, resumed_from="rig-sine-5mm"))


@dataclass
class Step:
    """When the daemon has been in ``state`` for ``settle`` cycles, send ``commands`` (one per cycle)."""

    state: OpState
    commands: list[Command]
    settle: int = 5
    argument: object = None
    arguments: dict[Command, object] = field(default_factory=dict)  # of the other commands that take one
    sent: list[tuple[OpState, Request]] = field(default_factory=list)


def refused_in(state: OpState) -> list[Command]:
    return [c for c in Command if decide(c, state) is not None]


class Script:
    def __init__(self, steps: list[Step]) -> None:
        self.steps = steps
        self.i = 0
        self.in_state = 0
        self.last: OpState | None = None
        self.pending: list[Command] = []
        self.done_at = -1

    def __call__(self, daemon: Daemon, now_ns: int) -> None:
        st = daemon.op_state()
        self.in_state = self.in_state + 1 if st is self.last else 0
        self.last = st
        if self.i >= len(self.steps):
            if self.done_at < 0:
                self.done_at = 0
                daemon.request_stop()
            return
        step = self.steps[self.i]
        if self.pending:
            cmd = self.pending.pop(0)
            arg = step.arguments.get(cmd, step.argument if cmd in (Command.LOAD, Command.START) else None)
            step.sent.append((st, operator_says(daemon, cmd, arg)))
            if not self.pending:
                self.i += 1
            return
        if st is step.state and self.in_state >= step.settle:
            self.pending = list(step.commands)


def _run(steps: list[Step], spy: bool = False, **cfg: dict) -> tuple:
    # wait "sleep": these runs judge no wake-up, and on the fake clock a plain sleep lands on the deadline where
    # sleep+spin reads it some 100 times a cycle
    loop = {"duration": 0.0, "wait": "sleep"}
    config = sim_config(loop=loop, reference={"autostart": False, "soft_start": 0.3}, **cfg)
    script = Script(steps)
    run = run_sim(config, on_cycle=script, mailbox=Mailbox(), spy=spy)
    assert script.i == len(steps), f"stuck before step {script.i}: {steps[script.i].state} (last {script.last})"
    return run, steps


def _check(steps: list[Step]) -> list[tuple[str, str, bool]]:
    cells = []
    for step in steps:
        for state, req in step.sent:
            assert req.reply is not None, (state, req.command)
            expected = decide(req.command, state)
            assert req.reply.accepted == (expected is None), (req.command, state, req.reply)
            if expected is not None:
                assert req.reply.reason == expected
            cells.append((req.command.value, state.value, req.reply.accepted))
    return cells


def test_every_cell_of_the_table_through_the_daemon() -> None:
    """Two scripted runs visit every state and send every command in it; together they cover the table."""
    a = [
        Step(OpState.INIT, [*refused_in(OpState.INIT), Command.STATUS], settle=1),
        Step(
            OpState.READY, [*refused_in(OpState.READY), Command.STATUS, Command.LOAD, Command.START], argument=PROGRAM
        ),
        Step(OpState.RUNNING, [*refused_in(OpState.RUNNING), Command.STATUS, Command.HOLD], settle=400),
        Step(OpState.HELD, [*refused_in(OpState.HELD), Command.STATUS, Command.RESUME], settle=300),
        Step(OpState.RUNNING, [Command.STOP], settle=300),
        Step(OpState.STOPPING, [*refused_in(OpState.STOPPING), Command.STATUS, Command.ABORT], settle=2),
        Step(OpState.FAULT, [*refused_in(OpState.FAULT), Command.STATUS, Command.RESET]),
        Step(OpState.READY, [Command.STATUS]),
    ]
    run_a, _ = _run(a, spy=True)
    b = [
        Step(OpState.INIT, [Command.ABORT], settle=1),
        Step(OpState.FAULT, [Command.RESET]),
        Step(OpState.READY, [Command.ABORT]),
        Step(OpState.FAULT, [Command.RESET]),
        Step(OpState.READY, [Command.RESUME_TEST], arguments={Command.RESUME_TEST: RESUMED}),
        Step(OpState.RUNNING, [Command.ABORT], settle=100),
        Step(OpState.FAULT, [Command.RESET]),
        Step(OpState.READY, [Command.START], argument=PROGRAM),
        Step(OpState.RUNNING, [Command.ABORT], settle=400),
        Step(OpState.FAULT, [Command.RESET]),
        Step(OpState.READY, [Command.START], argument=PROGRAM),
        Step(OpState.RUNNING, [Command.HOLD], settle=400),
        Step(OpState.HELD, [Command.STOP], settle=100),
        Step(OpState.READY, [Command.START], argument=PROGRAM, settle=20),  # back at home: start after stop
        Step(OpState.RUNNING, [Command.HOLD], settle=400),
        Step(OpState.HELD, [Command.ABORT], settle=100),
    ]
    run_b, _ = _run(b, spy=True)
    on, off, jog = {Command.HYDRAULICS: "on"}, {Command.HYDRAULICS: "off"}, {Command.JOG: 0.001}
    c = [  # the hydraulics switched by hand: HOLDING, and the commands that need it
        Step(OpState.INIT, [Command.STATUS], settle=1),
        Step(OpState.READY, [Command.HYDRAULICS], arguments=on),
        Step(OpState.HOLDING, [*refused_in(OpState.HOLDING), Command.STATUS, Command.JOG], arguments=jog, settle=50),
        # 500 cycles into HOLDING: the jog has reached its setpoint, where a start enters (one on its way is refused)
        Step(OpState.HOLDING, [Command.LOAD, Command.START], argument=PROGRAM, settle=500),
        Step(OpState.RUNNING, [Command.STOP], settle=300),
        Step(OpState.HOLDING, [Command.RESUME_TEST], arguments={Command.RESUME_TEST: RESUMED}, settle=50),
        Step(OpState.RUNNING, [Command.STOP], settle=300),
        Step(OpState.HOLDING, [Command.ABORT], settle=50),
        Step(OpState.FAULT, [Command.HYDRAULICS, Command.RESET], arguments=off),
        Step(OpState.READY, [Command.HYDRAULICS], arguments=on),
        Step(OpState.HOLDING, [Command.HYDRAULICS], arguments=off, settle=20),
        Step(OpState.READY, [Command.STATUS]),
    ]
    run_c, _ = _run(c, spy=True, hydraulics={"mode": "manual"})
    zero, to_force, to_position = {Command.ZERO: "force"}, {Command.MODE: "force"}, {Command.MODE: "position"}
    d = [  # a load cell with its calibration and a force law: zero and mode where the table takes them
        Step(OpState.INIT, [Command.STATUS], settle=1),
        Step(OpState.READY, [Command.ZERO], arguments=zero, settle=50),  # answered after its window
        Step(OpState.READY, [Command.HYDRAULICS], arguments=on, settle=200),
        Step(OpState.HOLDING, [Command.ZERO], arguments=zero, settle=50),
        Step(OpState.HOLDING, [Command.MODE], arguments=to_force, settle=200),
        Step(OpState.HOLDING, [Command.MODE], arguments=to_position, settle=400),
        Step(OpState.HOLDING, [Command.HYDRAULICS], arguments=off, settle=600),
        Step(OpState.READY, [Command.STATUS]),
    ]
    force = {"serial": "LC-1", "calibrated": date(2026, 1, 1), "due": date(9999, 1, 1), "full_scale": 1e5}
    run_d, _ = _run(
        d, spy=True, hydraulics={"mode": "manual"}, calibration={"force": force}, sim={"scenario": "specimen"},
        control={"model": "specimen", "force_controller": "eso-force"}, safety={"force_max": 3500.0},
    )  # fmt: skip
    cells = set(_check(a) + _check(b) + _check(c) + _check(d))
    covered = {(c, s) for c, s, _ in cells}
    missing = {(c.value, s.value) for c in Command for s in OpState} - covered
    # STOPPED: the daemon is exiting; its cell is answered on the way out (test below)
    assert missing == {(c.value, "STOPPED") for c in Command}, missing
    for run in (run_a, run_b, run_c, run_d):
        assert run.commands[-1] == (0.0, 0, 0)  # the last command is null, enable off
    # abort latches OPERATOR_ABORT, a reset never leads into motion
    faults = [e for e in run_b.report.events if e["to"] == "FAULT"]
    assert {e["fault"] for e in faults} == {"OPERATOR_ABORT"} and len(faults) == 5
    _no_motion_between_reset_and_start(run_b)


def _no_motion_between_reset_and_start(run) -> None:
    rows = run.rows
    ev = run.report.events
    t_reset = [e["t_s"] for e in ev if e["from"] == "FAULT" and e["to"] == "INIT"]
    t_start = [e["t_s"] for e in ev if e["from"] == "READY" and e["to"] == "ACTIVE"]
    for tr in t_reset:
        nxt = min([ts for ts in t_start if ts > tr], default=math.inf)
        window = (rows["t"] > tr) & (rows["t"] < nxt)
        assert window.any() and not (rows["enable"][window] > 0).any()


def test_the_daemon_comes_up_in_standby_without_autostart() -> None:
    """A rig config (autostart false): READY with the valve null, and nothing moves until a start."""
    steps = [Step(OpState.READY, [Command.STATUS], settle=2000)]
    run, _ = _run(steps, spy=True)
    assert [e["to"] for e in run.report.events] == ["READY", "STOPPED"]
    assert not any(enable for _, enable, _ in run.commands)
    assert steps[0].sent[0][1].reply.detail["status"]["op_state"] == "READY"


def test_commands_waiting_when_the_daemon_stops_are_answered_stopped() -> None:
    box = Mailbox()
    cfg = sim_config(loop={"duration": 0.2}, reference={"autostart": True})
    late: list[Request] = []

    def at_the_end(daemon: Daemon, now_ns: int) -> None:
        if daemon.supervisor.stop_requested and not late:
            late.extend(Request(c, "late operator", None, c.value) for c in Command)
            for r in late:
                daemon.operator.mailbox._q.append(r)

    run_sim(cfg, on_cycle=at_the_end, mailbox=box)
    assert late and all(r.reply is not None for r in late)
    for r in late:
        assert r.reply.accepted == (r.command is Command.STATUS)
        if r.command is not Command.STATUS:
            assert r.reply.reason == decide(r.command, OpState.STOPPED) and r.reply.state == "STOPPED"


def test_hold_resume_and_stop_are_bumpless_and_stop_ends_at_home() -> None:
    steps = [
        Step(OpState.READY, [Command.START], argument=PROGRAM),
        Step(OpState.RUNNING, [Command.HOLD], settle=700),  # mid-stroke, moving
        Step(OpState.HELD, [Command.RESUME], settle=500),
        Step(OpState.RUNNING, [Command.STOP], settle=450),
        Step(OpState.READY, [Command.STATUS], settle=50),
    ]
    run, _ = _run(steps)
    rows = run.rows
    active = np.isfinite(rows["yd"])
    yd, yd1 = rows["yd"][active], rows["yd1"][active]
    assert np.abs(np.diff(yd)).max() < 1e-4  # < 0.1 mm per ms anywhere: no step in position
    assert np.abs(np.diff(yd1)).max() < 2e-3  # velocity continuous (the sine's own change per ms is ~0.2 mm/s)
    end = rows[active][-1]
    home = PROGRAM.reference.home
    assert abs(end["yd"] - home) < 1e-9 and abs(end["y"] - home) < 1e-4  # at home within 0.1 mm
    assert [e["to"] for e in run.report.events][-2:] == ["READY", "STOPPED"]
    assert run.report.events[-2]["reason"].startswith("at home")


def test_a_program_with_an_end_goes_home_and_back_to_standby() -> None:
    steps = [Step(OpState.READY, [Command.START], argument=SHORT), Step(OpState.READY, [Command.STATUS], settle=10)]
    run, _ = _run(steps)
    assert [e["to"] for e in run.report.events] == ["READY", "ACTIVE", "READY", "STOPPED"]
    t_active = next(e["t_s"] for e in run.report.events if e["to"] == "ACTIVE")
    t_home = [e["t_s"] for e in run.report.events if e["to"] == "READY"][1]
    assert t_home - t_active > SHORT.reference.duration


def test_the_demo_program_runs_through_the_daemon_with_an_event_per_segment_and_ends_at_home() -> None:
    """configs/programs/demo.toml (hold, ramp, sine x5, drive file, repeat, home), checked and run as hild sim
    --program does: one progress event per top-level segment, in order, then home and READY."""
    from hild.app.programs import checked_program

    # Nothing here is judged on the command frames or the wake-ups: no spy bus copying every frame, and a plain
    # sleep onto the fake clock's deadline for sleep+spin's some 100 reads of it per cycle. The program is whole.
    cfg = sim_config(loop={"duration": 0.0, "wait": "sleep"})
    events: list[dict] = []

    def listen(daemon: Daemon, now_ns: int) -> None:
        if not daemon.operator.listeners:
            daemon.operator.listeners.append(events.append)

    program = checked_program(cfg, "demo", start=0.0)
    run = run_sim(cfg, on_cycle=listen, mailbox=Mailbox(), stop_when_done=True, armed=program, spy=False)
    segs = [e for e in events if e["event"] == "program" and "segments" in e]
    assert [e["segment"] for e in segs] == list(range(1, 7)) and segs[0]["segments"] == 6
    kinds = [re.match(r"segments\[\d+\] \((\w+)\)", e["segment_name"]).group(1) for e in segs]  # type: ignore[union-attr]
    assert kinds == ["hold", "ramp", "sine", "drive", "repeat", "home"]

    assert [e["to"] for e in run.report.events] == ["READY", "ACTIVE", "READY", "STOPPED"]
    rows = run.rows[np.isfinite(run.rows["yd"])]
    assert abs(rows["truth_y"][-1] - program.reference.home) < 1e-4  # at home within 0.1 mm
    assert np.abs(rows["truth_y"] - rows["yd"]).mean() < 0.05e-3  # tracked the whole program (mu < 0.05 mm)


def test_a_zero_whose_window_outlasts_the_wait_of_its_request_is_refused_and_one_that_can_wait_is_taken() -> None:
    """A zero is answered when its window ends. A request whose client stops waiting before that (its timeout_s
    shorter than ``[calibration] zero_window``) was taken all the same: the client told it was not answered
    (``hild ctl``: so never carried out), and the zero applied after it had given up. It is refused at once,
    naming both, and nothing is applied; a request that can wait for the window is taken."""
    box = Mailbox(clock=lambda: 0.0)  # the deadlines' clock stands still: the requests' waits are exact
    force = {"serial": "LC-1", "calibrated": date(2026, 6, 1), "due": date(2027, 6, 1), "full_scale": 100e3}
    cfg = sim_config(
        loop={"duration": 0.0}, reference={"autostart": False, "soft_start": 0.3},
        calibration={"force": force, "zero_window": 1.0}, sim={"scenario": "specimen"}, control={"model": "specimen"},
    )  # fmt: skip
    sent: list[Request] = []
    cycles = [0]

    def script(d: Daemon, _now: int) -> None:
        cycles[0] += 1
        if cycles[0] in (300, 400):  # a client waiting 0.9 s, then one waiting 1.1 s, for a window of 1 s
            req = Request(Command.ZERO, "test operator", "force", "zero force", deadline=0.9 if not sent else 1.1)
            assert d.operator.mailbox is not None
            d.operator.mailbox._q.append(req)
            sent.append(req)
        if cycles[0] == 1600:
            d.request_stop()

    run = run_sim(cfg, on_cycle=script, mailbox=box, today=lambda: date(2026, 12, 1))
    short, long = sent
    assert short.reply is not None and not short.reply.accepted, short.reply
    assert "calibration.zero_window = 1 s" in short.reply.reason and "0.9 s" in short.reply.reason
    assert long.reply is not None and long.reply.accepted and "force zeroed" in long.reply.reason, long.reply
    (rec,) = run.daemon.transducers.record
    assert rec["zero"] == run.daemon.transducers.zero["force"] != 0.0
