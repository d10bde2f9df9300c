"""The ``[[detectors]]`` acted on by the loop (hild.daemon.detector_actions), on the simulated clock: the daemon
in lock-step with the emulator, the shipped sine program driving each signal past a detector's bound (inside
``[safety]``), and per action the cycles from the first sample beyond the bound to the action, what the valve
did (the command and enable in the telemetry rows and on the bus), the state and op_state after, the event;
``start`` and ``resume`` refused naming a standing detector, ``reset`` clearing it. ``-s`` prints the table."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from hild.cli.ctl import format_status
from hild.daemon.commands import Command, Mailbox, OpState, decide
from hild.daemon.config import DaemonConfig, config_from_dict, paths_beside
from hild.daemon.detectors import SIGNALS
from hild.daemon.loop import Daemon
from hild.daemon.supervisor import Fault, State
from hild.paths import config_dir
from tests.daemon_support import SimRun, operator_says, run_sim

_runs = iter(range(10**6))
#: The longest run [cycles] (the loop's duration is unbounded in the scripted runs).
MAX_CYCLES = 6000


def det_config(detectors: list[dict[str, Any]], duration: float = 1.5, autostart: bool = True) -> DaemonConfig:
    """configs/sim.toml (the realistic plant, the 10 mm 1 Hz sine autostarted) with ``detectors``."""
    path = config_dir() / "sim.toml"
    raw = tomllib.loads(path.read_text())
    paths_beside(raw, path.parent)
    raw["can"]["channel"] = f"test-detector-actions-{next(_runs)}"
    raw["realtime"].update(sched_fifo=False, mlockall=False)
    raw["loop"]["duration"] = duration
    raw["detectors"] = detectors
    raw["reference"]["autostart"] = autostart
    return config_from_dict(raw, str(path))


@dataclass
class Watch:
    """An on_cycle hook: the op_state at the start of every cycle (after the last cycle's rare path), every event
    listeners get, the values the bank was given each cycle (exactly, not the rows' float32), and a script of
    commands ``(state, settle, command)``: sent once the daemon has been in ``state`` for ``settle`` cycles (and
    20 cycles after the last one); the run stops 300 cycles after the script's last command."""

    script: list[tuple[str, int, Command]] = field(default_factory=list)
    states: list[OpState] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    sent: list[tuple[int, OpState, Any]] = field(default_factory=list)
    seen: dict[int, tuple[float, ...]] = field(default_factory=dict)
    hydraulics_off: list[tuple[int, str]] = field(default_factory=list)
    in_state: int = 0

    def __call__(self, daemon: Daemon, now_ns: int) -> None:
        if not daemon.operator.listeners:
            daemon.operator.listeners.append(self.events.append)
            if daemon.detectors is not None:
                daemon.detectors.hydraulics_off = lambda n, reason: self.hydraulics_off.append((n, reason))
                check = daemon.detectors._check

                def seen(n: int, *values: float) -> Any:
                    self.seen[n] = values
                    return check(n, *values)

                daemon.detectors._check = seen  # type: ignore[method-assign]
        n = len(self.states)
        st = daemon.op_state()
        self.in_state = self.in_state + 1 if self.states and self.states[-1] is st else 0
        self.states.append(st)
        if self.script:
            state, settle, cmd = self.script[0]
            if st.value == state and self.in_state >= settle and (not self.sent or n - self.sent[-1][0] >= 20):
                self.script.pop(0)
                self.sent.append((n, st, operator_says(daemon, cmd)))
        elif self.sent and n - self.sent[-1][0] == 300:
            daemon.request_stop()
        if n == MAX_CYCLES:  # a script that never gets its state: the run ends, the test says where it stuck
            daemon.request_stop()

    def detector_events(self, tripped: bool = True) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == "detector" and e["tripped"] is tripped]

    def signal(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(cycles, values) of one signal as the bank was given it."""
        cycles = np.array(sorted(self.seen))
        return cycles, np.array([self.seen[c][SIGNALS.index(name)] for c in cycles])


def run(
    detectors: list[dict[str, Any]],
    script: list[tuple[str, int, Command]] | None = None,
    duration: float = 1.5,
    spy: bool = False,
) -> tuple[SimRun, Watch]:
    w = Watch(script=list(script or ()))
    r = run_sim(det_config(detectors, duration), on_cycle=w, mailbox=Mailbox(), spy=spy)
    assert not w.script, f"the script stuck at {w.script[0]} (last state {w.states[-1]})"
    return r, w


@pytest.fixture(scope="module")
def baseline() -> tuple[SimRun, Watch]:
    """What each signal does in the same run (a detector that never trips records the values): the bounds are
    put where the sine goes past them, inside [safety]."""
    return run([{"name": "never", "signal": "position", "upper": 0.049, "action": "indicate"}])


@pytest.fixture(scope="module")
def plain() -> SimRun:
    """The same run without any detector."""
    return run([])[0]


def bound_past(baseline: tuple[SimRun, Watch], signal: str, fraction: float = 0.6) -> float:
    """An upper bound the baseline run's signal goes past (``fraction`` of its largest value)."""
    return float(fraction * baseline[1].signal(signal)[1].max())


def first_run_beyond(w: Watch, signal: str, upper: float, persistence: int, after: int = -1) -> int:
    """The cycle of the first sample of the first run of ``persistence`` cycles in a row above ``upper`` (from
    cycle ``after + 1``; -1: none)."""
    cycles, x = w.signal(signal)
    count = 0
    for c, v in zip(cycles, x, strict=True):
        if c <= after:
            continue
        count = count + 1 if v > upper else 0
        if count == persistence:
            return int(c) - persistence + 1
    if after >= 0:
        return -1
    raise AssertionError(f"{signal} never {persistence} cycles above {upper}")


TABLE: list[dict[str, Any]] = []
VELOCITY_BOUND = 0.045  # m/s


def _table_row(signal: str, action: str, persistence: int, first: int, trip: int, acted: int, r: SimRun,
               w: Watch, after: str) -> None:  # fmt: skip
    row = r.rows[r.rows["cycle"] == acted][0]
    TABLE.append({
        "signal": signal, "action": action, "persistence": persistence, "first": first, "trip": trip,
        "to_trip": trip - first + 1, "to_action": acted - trip, "u": float(row["u"]), "enable": int(row["enable"]),
        "after": after,
    })  # fmt: skip


def _trip_event(w: Watch, name: str) -> dict[str, Any]:
    ev = [e for e in w.detector_events() if e["detector"] == name]
    assert ev, w.events
    return ev[0]


# --- interlock and hydraulics_off: the valve null in the trip's own cycle ------------------------------------


INTERLOCKS = [
    ("position", "interlock", 3, Fault.DETECTOR_INTERLOCK),
    ("load_pressure", "hydraulics_off", 2, Fault.DETECTOR_HYDRAULICS_OFF),
    ("velocity", "interlock", 5, Fault.DETECTOR_INTERLOCK),
]


@pytest.mark.parametrize(("signal", "action", "persistence", "fault"), INTERLOCKS)
def test_an_interlock_nulls_the_valve_in_the_cycle_it_trips(
    baseline: tuple[SimRun, Watch], signal: str, action: str, persistence: int, fault: Fault
) -> None:
    # velocity is the position's difference per cycle through [safety] velocity_filter (3 ms): this plant's
    # sensor noise (std ~58 mm/s raw at 1 kHz, ~16 mm/s filtered) beside the sine's 63 mm/s peak
    upper = VELOCITY_BOUND if signal == "velocity" else bound_past(baseline, signal)
    name = f"{signal}-{action}"
    d = {"name": name, "signal": signal, "upper": upper, "action": action, "persistence": persistence}
    r, w = run([d], script=[("FAULT", 5, Command.START), ("FAULT", 5, Command.RESET)], duration=1.2, spy=True)
    rows = r.rows
    first = first_run_beyond(w, signal, upper, persistence)
    trip = first + persistence - 1  # the persistence-th cycle beyond: exactly
    at = rows[rows["cycle"] == trip][0]
    before = rows[rows["cycle"] == trip - 1][0]
    assert before["enable"] and before["state"] == int(State.ACTIVE) and before["fault"] == 0
    assert at["u"] == 0.0 and not at["enable"]  # that very cycle: 0 extra cycles
    assert at["state"] == int(State.FAULT) and at["fault"] == int(fault)
    assert r.commands[trip] == (0.0, 0, 0) and r.commands[trip - 1][1] == 1  # the frames on the bus say the same
    after = rows[rows["cycle"] > trip]
    assert not after["enable"].any() and not after["u"].any()
    ev = _trip_event(w, name)
    assert ev["cycle"] == trip and ev["bound"] == upper and ev["value"] > upper and ev["action"] == action
    assert ev["signal"] == signal and ev["state"] == "FAULT"
    latched = next(e for e in r.report.events if e["to"] == "FAULT")
    assert latched["fault"] == fault.name and latched["reason"].startswith(f"detector {name!r} ({action})")
    assert w.states[trip + 1] is OpState.FAULT
    assert w.hydraulics_off == ([(trip, latched["reason"])] if action == "hydraulics_off" else [])
    (_, _, start), (k, _, reset) = w.sent  # in FAULT: start refused by the table, reset clears fault and bank
    assert not start.reply.accepted and start.reply.reason == decide(Command.START, OpState.FAULT)
    assert reset.reply.accepted and f"detectors reset: {name!r}" in reset.reply.reason
    # taken on cycle k's rare path: INIT from cycle k + 1, checked afresh from there; a value still beyond
    # trips it again after its persistence, one back inside lets the daemon come up READY (never into motion)
    again = first_run_beyond(w, signal, upper, persistence, after=k)
    to = [e["to"] for e in r.report.events]
    assert not rows[rows["cycle"] > k]["enable"].any()
    if again < 0:
        assert to[-3:] == ["INIT", "READY", "STOPPED"]
    else:
        assert to[-3:] == ["INIT", "FAULT", "STOPPED"]
        assert [e["cycle"] for e in w.detector_events()] == [trip, again + persistence - 1]
        assert rows[rows["cycle"] == again + persistence - 1][0]["fault"] == int(fault)
    _table_row(signal, action, persistence, first, trip, trip, r, w, "FAULT " + fault.name)


# --- hold and stop: the program holds or goes home, the loop keeps controlling ------------------------------


def test_a_hold_detector_holds_the_program_and_refuses_resume_until_reset(baseline: tuple[SimRun, Watch]) -> None:
    upper = bound_past(baseline, "following_error")
    d = {"name": "lag", "signal": "following_error", "upper": upper, "action": "hold", "persistence": 4}
    script = [("HELD", 500, Command.RESUME), ("HELD", 0, Command.START), ("HELD", 0, Command.RESET),
              ("HELD", 0, Command.RESUME)]  # fmt: skip
    r, w = run([d], script=script, duration=0.0)
    rows = r.rows
    first = first_run_beyond(w, "following_error", upper, 4)
    trip = first + 3
    ev = _trip_event(w, "lag")
    assert ev["cycle"] == trip and ev["bound"] == upper and ev["action"] == "hold"
    held = next(e for e in w.events if e["event"] == "program" and e.get("detector") == "lag")
    assert held["cycle"] == trip  # the rare path of the trip's cycle, after its write
    assert w.states[trip] is OpState.RUNNING and w.states[trip + 1] is OpState.HELD
    window = rows[(rows["cycle"] >= first - 5) & (rows["cycle"] <= trip + 400)]
    assert window["enable"].all() and (window["state"] == int(State.ACTIVE)).all()  # never let go of the valve
    frozen = rows[(rows["cycle"] > trip + 300) & (rows["cycle"] < w.sent[2][0])]
    assert np.ptp(frozen["yd"]) < 1e-9 and np.abs(frozen["yd1"]).max() < 1e-9  # the reference stands still
    (_, s1, resume), (_, _, start), (n_reset, _, reset), (_, _, resume2) = w.sent
    assert s1 is OpState.HELD and not resume.reply.accepted
    assert resume.reply.reason.startswith("detector 'lag' (hold) is tripped: reset it first")
    assert not start.reply.accepted and start.reply.reason == decide(Command.START, OpState.HELD)
    assert reset.reply.accepted and reset.reply.reason == "detectors reset: 'lag' (nothing moves)"
    assert w.states[n_reset + 1] is OpState.HELD  # reset never moves: still held, still controlling
    assert resume2.reply.accepted and resume2.reply.reason == "resumed"
    _table_row("following_error", "hold", 4, first, trip, trip, r, w, "ACTIVE, HELD (reference frozen)")


def test_a_stop_detector_takes_the_program_home_and_refuses_start_until_reset(baseline: tuple[SimRun, Watch]) -> None:
    upper = bound_past(baseline, "position", 0.6)
    d = {"name": "far", "signal": "position", "upper": upper, "action": "stop", "persistence": 2}
    script = [("READY", 50, Command.START), ("READY", 0, Command.STATUS), ("READY", 0, Command.RESET),
              ("READY", 0, Command.START)]  # fmt: skip
    r, w = run([d], script=script, duration=0.0)
    rows = r.rows
    first = first_run_beyond(w, "position", upper, 2)
    trip = first + 1
    ev = _trip_event(w, "far")
    assert ev["cycle"] == trip and ev["bound"] == upper and ev["action"] == "stop"
    assert w.states[trip] is OpState.RUNNING and w.states[trip + 1] is OpState.STOPPING
    at_home = int(rows["cycle"][(rows["cycle"] > trip) & (rows["state"] != int(State.ACTIVE))][0])
    home = rows[(rows["cycle"] >= trip) & (rows["cycle"] < at_home)]  # the move home, to READY
    assert home["enable"].all() and abs(home["yd"][-1] - 0.0) < 1e-9  # controlled all the way home
    ready = next(e for e in r.report.events if e["to"] == "READY" and e["t_s"] > 0.1)
    assert ready["reason"].startswith("at home")
    (_, s1, start), (_, _, status), (_, _, reset), (_, _, start2) = w.sent
    assert s1 is OpState.READY and not start.reply.accepted
    assert start.reply.reason.startswith("detector 'far' (stop) is tripped: reset it first")
    assert status.reply.detail["status"]["detectors"] == ["far"]  # status shows what is tripped
    assert "  detectors far tripped (reset clears them)" in format_status(status.reply.as_dict())
    assert reset.reply.accepted and reset.reply.reason == "detectors reset: 'far' (nothing moves)"
    assert start2.reply.accepted
    _table_row("position", "stop", 2, first, trip, trip, r, w, "ACTIVE, STOPPING -> READY at home")


def test_a_reset_signal_resets_the_detectors_too(baseline: tuple[SimRun, Watch]) -> None:
    """SIGUSR1 (the signal flag) while a hold detector holds the program: the bank is reset (not ignored as a
    reset with nothing latched), nothing moves; the operator then resumes."""
    upper = bound_past(baseline, "following_error")
    d = {"name": "lag", "signal": "following_error", "upper": upper, "action": "hold", "persistence": 4}
    flagged: list[int] = []

    def hook(daemon: Daemon, now_ns: int) -> None:
        w(daemon, now_ns)
        n = len(w.states) - 1
        if w.states[-1] is OpState.HELD and w.in_state == 200 and not flagged:
            flagged.append(n)
            daemon.signals.reset = True  # what SIGUSR1's handler sets; taken at the top of this cycle
        if flagged and n == flagged[0] + 30:
            w.sent.append((n, w.states[-1], operator_says(daemon, Command.RESUME)))
        if flagged and n == flagged[0] + 300:
            daemon.request_stop()

    w = Watch()
    run_sim(det_config([d], 0.0), on_cycle=hook, mailbox=Mailbox())
    assert flagged and not any(e["event"] == "reset_ignored" for e in w.events)
    assert all(s is OpState.HELD for s in w.states[flagged[0] : flagged[0] + 30])
    (_, _, resume), = w.sent
    assert resume.reply.accepted and resume.reply.reason == "resumed"


def test_a_detector_standing_at_the_first_ready_refuses_the_autostart() -> None:
    """A stop detector beyond from the first sample (the piston at 0 below its lower bound): checked from INIT
    on, so the autostart is refused as an operator's start would be, and nothing moves."""
    d = {"name": "low", "signal": "position", "lower": 0.001, "action": "stop"}
    w = Watch()

    def hook(daemon: Daemon, now_ns: int) -> None:
        w(daemon, now_ns)
        if len(w.states) == 300:
            daemon.request_stop()

    r = run_sim(det_config([d], 0.0), on_cycle=hook, mailbox=Mailbox(), spy=True)
    first = min(w.seen)  # the first cycle both sensors had a sample: tripped there (persistence 1)
    assert _trip_event(w, "low")["cycle"] == first and w.states[first + 1] is OpState.INIT
    refused = [e for e in w.events if e["event"] == "command" and e.get("who") == "autostart"]
    assert len(refused) == 1 and refused[0]["reason"].startswith("detector 'low' (stop) is tripped")
    assert [e["to"] for e in r.report.events] == ["READY", "STOPPED"]
    assert not r.rows["enable"].any() and not any(en for _, en, _ in r.commands)


# --- indicate: an event, nothing else ----------------------------------------------------------------------


def test_an_indicate_detector_is_events_alone_and_the_valve_does_exactly_what_it_did(
    baseline: tuple[SimRun, Watch], plain: SimRun
) -> None:
    upper = bound_past(baseline, "command")
    d = {"name": "effort", "signal": "command", "upper": upper, "action": "indicate", "latched": False,
         "hysteresis": 0.1 * upper}  # fmt: skip
    r, w = run([d], duration=1.5)
    rows = r.rows
    first = first_run_beyond(w, "command", upper, 1)
    trips, clears = w.detector_events(True), w.detector_events(False)
    assert trips[0]["cycle"] == first and trips[0]["value"] > upper and trips[0]["state"] == "RUNNING"
    assert clears and clears[0]["cycle"] > first and clears[0]["bound"] == pytest.approx(0.9 * upper)
    n = min(len(rows), len(plain.rows))
    for col in ("u", "enable", "state", "fault"):  # the same run, cycle for cycle, as without any detector
        assert np.array_equal(rows[col][:n], plain.rows[col][:n]), col
    assert not any(e["event"] == "program" and e.get("detector") for e in w.events)
    _table_row("command", "indicate (unlatched)", 1, first, first, first, r, w, "ACTIVE, RUNNING (unchanged)")


def test_the_table_of_actions(
    baseline: tuple[SimRun, Watch], plain: SimRun, capsys: pytest.CaptureFixture[str]
) -> None:
    """The table of every action (cycles from the event to the action, what the valve did), printed (``pytest
    -s``): from the tests above when they ran in this process, else by running them here."""
    if len(TABLE) < 6:
        TABLE.clear()
        for params in INTERLOCKS:
            test_an_interlock_nulls_the_valve_in_the_cycle_it_trips(baseline, *params)
        test_a_hold_detector_holds_the_program_and_refuses_resume_until_reset(baseline)
        test_a_stop_detector_takes_the_program_home_and_refuses_start_until_reset(baseline)
        test_an_indicate_detector_is_events_alone_and_the_valve_does_exactly_what_it_did(baseline, plain)
    lines = [
        "| signal | action | persistence | first beyond | trip | cycles to trip | cycles trip -> action | valve at the"
        " action (u V, enable) | after |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for t in TABLE:
        lines.append(
            f"| {t['signal']} | {t['action']} | {t['persistence']} | {t['first']} | {t['trip']} | {t['to_trip']} |"
            f" {t['to_action']} | {t['u']:+.3f}, {t['enable']} | {t['after']} |"
        )
        assert t["to_trip"] == t["persistence"] and t["to_action"] == 0
    with capsys.disabled():
        print("\n" + "\n".join(lines))
    assert math.isfinite(sum(t["u"] for t in TABLE))


def test_the_velocity_detectors_see_the_motion_through_the_filter_not_the_sensor_noise() -> None:
    """At standstill in READY the raw position difference on this plant's sensor noise (40 um rms) reaches past
    150 mm/s in seconds; through ``[safety] velocity_filter`` (3 ms) an 80 mm/s detector stays quiet, and a
    NaN sample is still beyond every bound (checked as NaN that cycle; the filter starts again at rest)."""
    d = {"name": "creep", "signal": "velocity", "upper": 0.08, "lower": -0.08, "action": "indicate"}
    w = Watch()
    r = run_sim(det_config([d], 1.0, autostart=False), on_cycle=w, mailbox=Mailbox())
    _, v = w.signal("velocity")
    assert np.isfinite(v).all() and np.abs(v).max() < 0.08 and not w.detector_events()
    _, y = w.signal("position")
    raw = np.diff(y) * 1000.0
    assert np.abs(raw).max() > 0.15  # what an unfiltered detector would have seen (and tripped on)
    assert r.cfg.safety.velocity_filter == 0.003 and set(w.states) == {OpState.INIT, OpState.READY}
    actions = r.daemon.detectors
    assert actions is not None
    actions.v = 0.0
    nan_first = actions.cycle(10**6, math.nan, 1e6, 1e6, math.nan, 0.0, 0)  # NaN position: beyond, fails safe
    assert actions.v == 0.0 and not nan_first  # indicate: no valve action, the filter back at rest
    assert actions.bank.tripped() == ["creep"]
