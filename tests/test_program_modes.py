"""A program's segments in position and in force control (``mode = "position"|"force"``), through the daemon on
the simulated clock: at each change of mode at a segment boundary the other law takes over bumplessly (the same
hand-over as ``hild ctl mode``: the new law reset at the measured position, pressure and force and the old
law's last command; the new mode's reference from the measured value); the status and the events say the mode;
a stop in a force segment hands back to position control and goes home. The check refuses force segments on a
rig that cannot play them and a way in that leaves the limits, naming the segment and the key; the new keys are
hostile-tested.

The rig is tests/test_force_mode.py's (configs/sim.toml on the specimen scenario: a 1e6 N/m softening specimen
read by a load cell with 5 N of noise, the ESO force law), with the hydraulics always on and the program run
from the first READY."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.app import programs
from hild.app.programs import checked_program, force_limits
from hild.daemon.commands import Command, Mailbox, OpState
from hild.daemon.config import DaemonConfig
from hild.daemon.loop import Daemon
from hild.daemon.operation import ProgramRun
from hild.errors import ProgramError, ProgramLimitError
from hild.model.program import program_from_dict
from hild.model.program_check import check_program, program_limits
from hild.model.reference import ProgramReference
from tests.daemon_support import SimRun, operator_says, run_sim, sim_config
from tests.test_force_mode import force_rig

pytestmark = pytest.mark.xdist_group("force-mode")

HOLD_S = 1.0
#: position -> force -> position: ramp 1.5 mm into the specimen (about 1.4 kN) and hold it; hold the measured
#: force, ramp it to 2 kN and hold it; hold the measured position, then ramp back to 0.
SEGMENTS: list[dict[str, Any]] = [
    {"type": "ramp", "to": 0.0015, "velocity": 0.005},
    {"type": "hold", "seconds": HOLD_S},
    {"type": "hold", "seconds": HOLD_S, "mode": "force"},
    {"type": "ramp", "to": 2000.0, "velocity": 1000.0, "mode": "force"},
    {"type": "hold", "seconds": HOLD_S, "mode": "force"},
    {"type": "hold", "seconds": HOLD_S},
    {"type": "ramp", "to": 0.0, "velocity": 0.005},
]
MAX_CYCLES = 12_000


def _raw(segments: list[dict[str, Any]] | None = None, **header: Any) -> dict[str, Any]:
    return {"program": {"name": "modes", **header}, "segments": copy.deepcopy(segments or SEGMENTS)}


def _rig() -> DaemonConfig:
    return force_rig(hydraulics={"mode": "always"}, reference={"autostart": True})


def _checked(cfg: DaemonConfig, raw: dict[str, Any]) -> ProgramReference:
    ref = program_from_dict(raw).compile(start=0.0, rate=cfg.loop.rate)
    check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate,
                  force_limits(cfg))  # fmt: skip
    return ref


class Log:
    """Per cycle: the measured force and position, whether the loop is in force control, the op state, the
    status's program mode and control; every event; an operator's command at a condition (``then``)."""

    def __init__(self, then: tuple[Any, Command] | None = None) -> None:
        self.f: list[float] = []
        self.y: list[float] = []
        self.force: list[bool] = []
        self.op: list[str] = []
        self.status: list[tuple[str, str]] = []
        self.events: list[dict[str, Any]] = []
        self.then = then
        self.sent: Any = None

    def __call__(self, d: Daemon, _now: int) -> None:
        if not d.operator.listeners:
            d.operator.listeners.append(self.events.append)
        m = d.driver.measurement
        self.f.append(m.force.f)
        self.y.append(m.position.y)
        self.force.append(d.motion.force)
        self.op.append(d.op_state().value)
        st_ = d.operator.last_status or {}
        self.status.append((str(st_.get("program", {}).get("mode", "")), str(st_.get("control", ""))))
        if self.then is not None and self.sent is None and self.then[0](self):
            self.sent = operator_says(d, self.then[1])
        if d.ring.written > MAX_CYCLES:
            d.request_stop()


def _play(raw: dict[str, Any], log: Log) -> SimRun:
    cfg = _rig()
    ref = _checked(cfg, raw)
    return run_sim(cfg, on_cycle=log, mailbox=Mailbox(), stop_when_done=True,
                   armed=ProgramRun("modes", ref, source="test"))  # fmt: skip


def _step_noise(u: np.ndarray, window: slice, n: int = 20) -> float:
    """The largest change of the n-cycle mean of ``u`` from one n cycles to the next inside ``window``."""
    x = u[window]
    c = np.concatenate(([0.0], np.cumsum(x)))
    means = (c[n:] - c[:-n]) / n
    return float(np.abs(means[n:] - means[:-n]).max())


def _note(what: str, **figures: float) -> None:
    """The figures the closing note quotes (printed with -s)."""
    print(f"\n{what}: " + ", ".join(f"{k} {v:.4g}" for k, v in figures.items()))


def test_a_program_position_force_position_switches_bumplessly_at_its_segment_boundaries() -> None:
    log = Log()
    run = _play(_raw(), log)
    assert run.report.fault == "NONE", run.report.reason
    force = np.array(log.force)
    switches = np.flatnonzero(np.diff(force.astype(int))) + 1  # the first cycle in the new mode
    assert len(switches) == 2, switches
    to_f, to_p = (int(k) for k in switches)
    assert force[to_f] and not force[to_p]
    # at the boundaries the program compiled: segment 3 begins after the 0.3 s ramp (and its brake) and 1 s
    # hold; segment 6 after 1 s of hold, the ramp to 2 kN from the measured force and another 1 s
    assert 1200 < to_f < 1500 and 3 * HOLD_S * 1000 < to_p - to_f < 3 * HOLD_S * 1000 + 1200, (to_f, to_p)
    modes = [e for e in log.events if e["event"] == "mode"]
    assert [(e["mode"], e["segment"]) for e in modes] == [("force", 3), ("position", 6)], modes
    assert "force control from the measured +1" in modes[0]["reason"]
    assert "position control from the measured +2." in modes[1]["reason"]
    seg_events = {e["segment"]: e["mode"] for e in log.events if e["event"] == "program" and "segment" in e
                  and "segments" in e}  # fmt: skip
    assert seg_events[2] == "position" and seg_events[3] == "force" and seg_events[6] == "position"
    assert ("force", "force") in log.status[to_f + 50 : to_p] and ("position", "position") in log.status[to_p + 50 :]
    assert run.daemon.motion.done and run.daemon.motion.completed == 1 and log.op[-1] == "READY"

    u, f, y = run.rows["u"], np.array(log.f), np.array(log.y)
    pos_quiet = slice(to_f - 600, to_f - 50)  # holding the position (segment 2)
    force_quiet = slice(to_p - 900, to_p - 50)  # holding 2 kN (segment 5)
    pos_after = slice(to_p + 300, to_p + 950)  # holding the position again (segment 6)
    # bumpless in the command: its largest step across each switch within the larger of the two laws' own steps
    # while they hold (as for `hild ctl mode`), and the change of its 20-cycle mean across the switch within
    # the largest such change while they hold
    du_noise = max(float(np.abs(np.diff(u[w])).max()) for w in (pos_quiet, force_quiet, pos_after))
    shift_noise = max(_step_noise(u, w) for w in (pos_quiet, force_quiet, pos_after))
    du = {k: float(np.abs(np.diff(u[at - 2 : at + 20])).max()) for k, at in (("to_force", to_f), ("to_position", to_p))}
    shift = {k: float(abs(u[at : at + 20].mean() - u[at - 20 : at].mean())) for k, at in (("to_force", to_f),
                                                                                          ("to_position", to_p))}  # fmt: skip
    for k in du:
        assert du[k] <= 1.5 * du_noise and shift[k] <= 1.5 * shift_noise, (k, du, du_noise, shift, shift_noise)
    # the other quantity, and the one the new law takes: within their spread while the loop held them
    f_noise = float(np.abs(f[pos_quiet] - f[pos_quiet].mean()).max())  # the force, in position control
    y_noise = float(np.abs(y[pos_quiet] - y[pos_quiet].mean()).max())
    yf_noise = float(np.abs(y[force_quiet] - y[force_quiet].mean()).max())  # the position, in force control
    ff_noise = float(np.abs(f[force_quiet] - f[force_quiet].mean()).max())
    after = 200
    dy_to_f = float(np.abs(y[to_f : to_f + after] - y[to_f - 50 : to_f].mean()).max())
    df_to_f = float(np.abs(f[to_f : to_f + after] - f[to_f - 50 : to_f].mean()).max())
    dy_to_p = float(np.abs(y[to_p : to_p + after] - y[to_p - 50 : to_p].mean()).max())
    df_to_p = float(np.abs(f[to_p : to_p + after] - f[to_p - 50 : to_p].mean()).max())
    assert dy_to_f <= 2.0 * y_noise + 2e-5 and df_to_f <= 2.0 * f_noise + 10.0, (dy_to_f, y_noise, df_to_f, f_noise)
    assert dy_to_p <= 2.0 * yf_noise + 2e-5 and df_to_p <= 2.0 * f_noise + 10.0, (dy_to_p, yf_noise, df_to_p, f_noise)
    # the force run held the measured force (not a compiled level), then ramped to 2 kN and held it
    first_hold = f[to_f + 100 : to_f + int(HOLD_S * 1000) - 50]
    assert abs(first_hold.mean() - f[to_f - 50 : to_f].mean()) < 10.0
    assert abs(f[force_quiet].mean() - 2000.0) < 10.0 and f[force_quiet].std() < 15.0
    # ...and the position run held the measured position, then went back to 0
    assert abs(np.mean(y[pos_after]) - y[to_p - 50 : to_p].mean()) < 1e-4
    yd = run.rows["yd"][np.isfinite(run.rows["yd"])]
    assert abs(yd[-1]) < 1e-9 and abs(y[-100:].mean()) < 1e-3  # home: the reference at 0, the piston coming in
    _note("program-modes", du_noise=du_noise, du_to_force=du["to_force"], du_to_position=du["to_position"],
          shift_noise=shift_noise, shift_to_force=shift["to_force"], shift_to_position=shift["to_position"],
          y_noise_mm=y_noise * 1e3, dy_to_force_mm=dy_to_f * 1e3, f_noise=f_noise, df_to_force=df_to_f,
          yf_noise_mm=yf_noise * 1e3, dy_to_position_mm=dy_to_p * 1e3, ff_noise=ff_noise, df_to_position=df_to_p)


def test_a_stop_in_a_force_segment_hands_back_to_position_control_and_goes_home() -> None:
    log = Log(then=(lambda lg: len(lg.force) > 1 and sum(lg.force) > 500, Command.STOP))
    run = _play(_raw(), log)
    assert run.report.fault == "NONE", run.report.reason
    assert log.sent is not None and log.sent.reply.accepted, log.sent.reply
    force = np.array(log.force)
    on = np.flatnonzero(force)
    assert on.size and not force[on[-1] + 1 :].any() and on[-1] - on[0] < 600  # back in position at the stop
    modes = [e for e in log.events if e["event"] == "mode"]
    assert [e["mode"] for e in modes] == ["force", "position"] and "then home" in modes[1]["reason"]
    yd = run.rows["yd"][np.isfinite(run.rows["yd"])]
    assert run.daemon.motion.stopped and log.op[-1] == "READY" and abs(yd[-1]) < 1e-9


# -- the check: what a rig can play --------------------------------------------------------------------------


def _refused(cfg: DaemonConfig, raw: dict[str, Any]) -> str:
    with pytest.raises(ProgramLimitError) as err:
        _checked(cfg, raw)
    return str(err.value)


def test_force_segments_on_a_rig_without_a_force_law_are_refused_naming_each_segment_and_the_key() -> None:
    text = _refused(sim_config(), _raw())
    for seg in ("segments[2] (hold)", "segments[3] (ramp)", "segments[4] (hold)"):
        assert f"{seg}: mode = 'force': this rig has no force law to play it (control.force_controller" in text
    assert "segments[1] (hold): mode" not in text and "segments[5]" not in text
    _checked(force_rig(), _raw())  # the rig with a force law plays it


@pytest.fixture()
def worker():  # type: ignore[no-untyped-def]
    yield
    programs.close_worker()  # the worker this test started, by its own handle


def _program_file(folder: Path, segments: list[dict[str, Any]]) -> None:
    import tomli_w

    folder.mkdir(exist_ok=True)
    (folder / "modes.toml").write_text(tomli_w.dumps(_raw(segments)))


def test_force_segments_against_an_emulated_plant_without_a_specimen_are_refused_by_the_check_process(
    tmp_path: Path, worker: None
) -> None:
    """On the virtual bus the emulated plant is the config's [sim] scenario: without a [specimen] no load cell
    reads a force, and the program is refused naming the segment, the key and the scenario; the specimen
    scenario plays it."""
    d = tmp_path / "programs"
    _program_file(d, SEGMENTS)
    no_cell = force_rig(sim={"scenario": "realistic"})
    with pytest.raises(ProgramLimitError) as err:
        checked_program(no_cell, "modes", start=0.0, folders=(d, d))
    text = str(err.value)
    assert "segments[2] (hold): mode = 'force': the emulated plant (sim.scenario" in text
    assert "'realistic') has no [specimen]" in text
    run = checked_program(force_rig(), "modes", start=0.0, folders=(d, d))
    assert run.reference.mode_marks() and run.name == "modes"
    # a position-only program needs no specimen
    _program_file(d, [{"type": "hold", "seconds": 0.2}])
    assert checked_program(no_cell, "modes", start=0.0, folders=(d, d)).name == "modes"


def test_a_force_beyond_force_max_and_a_way_back_outside_the_limits_are_refused_naming_the_segment() -> None:
    raw = _raw()
    raw["segments"][3]["to"] = 3450.0
    text = _refused(force_rig(), raw)
    assert "segments[2] (hold): the way in after the change to force control goes to +3450.0 N, beyond " in text
    assert "safety.force_max" in text and "= 3500 N less 2 %" in text
    raw = _raw()
    raw["segments"][6]["to"] = 0.049
    text = _refused(force_rig(), raw)
    assert "segments[5] (hold): the way in after the change to position control goes to +49.00 mm, outside " in text
    raw = _raw()
    raw["segments"][6]["velocity"] = 1.5
    text = _refused(force_rig(), raw)
    assert "segments[5] (hold): the way in after the change to position control: velocity 1.5 m/s" in text


@pytest.mark.parametrize(
    ("segment", "message"),
    [
        ({"type": "sine", "amplitude": 100.0, "frequency": 1.0, "cycles": 3, "mode": "force"},
         r"segments\[3\] \(sine\): offset: a sine right after the change to force control at segments\[2\] \(hold\) "
         r"starts where the force is measured at the change"),
        ({"type": "repeat", "count": 2, "segments": [{"type": "hold", "seconds": 0.1, "mode": "force"}]},
         r"segments\[3\] \(repeat\): a repeat block right after the change to force control at segments\[2\]"),
    ],
)  # fmt: skip
def test_a_force_run_must_name_the_level_it_goes_to_before_a_sine_without_offset_or_a_block(
    segment: dict[str, Any], message: str
) -> None:
    segs = copy.deepcopy(SEGMENTS)
    segs[3] = segment
    with pytest.raises(ProgramError, match=message):
        program_from_dict(_raw(segs)).compile(start=0.0, rate=1000.0)


# -- hostile values of the new keys ----------------------------------------------------------------------------

GARBAGE: list[Any] = [None, "", "Force", "FORCE", " force", "position\x00", "x" * 100_000, [], {}, [[[[[]]]]],
                      {"a": {"b": {"c": {}}}}, math.nan, math.inf, -math.inf, 10**400, -1, 0, True, 1e308, "1000"]  # fmt: skip


@pytest.mark.parametrize("value", GARBAGE, ids=[str(i) for i in range(len(GARBAGE))])
def test_a_mode_that_is_not_position_or_force_is_refused_naming_the_segment(value: Any) -> None:
    raw = _raw()
    raw["segments"][2]["mode"] = value
    with pytest.raises(ProgramError) as err:
        program_from_dict(raw)
    text = str(err.value)
    assert "segments[2] (hold): mode = " in text and "must be 'position' or 'force'" in text, text
    assert len(text) < 2000 and "Traceback" not in text


@pytest.mark.parametrize("key", ["force_rate", "force_acceleration"])
def test_non_finite_huge_or_wrong_type_force_rates_are_refused_naming_the_key_and_its_bound(key: str) -> None:
    for value in GARBAGE:
        raw = _raw(**{key: value})
        with pytest.raises(ProgramError) as err:
            program_from_dict(raw)
        text = str(err.value)
        assert f"program: {key} = " in text and len(text) < 2000, (value, text)
        unit = "[N/s]" if key == "force_rate" else "[N/s^2]"
        assert unit in text, text
    assert "less than or equal to 10000000 [N/s]" in str(pytest.raises(ProgramError, program_from_dict,
                                                                        _raw(force_rate=1e8)).value)  # fmt: skip
    program_from_dict(_raw(**{key: 500.0}))  # a finite rate in range is fine


@pytest.mark.parametrize(
    ("segment", "message"),
    [
        ({"type": "home", "mode": "force"}, r"\(home\): mode = 'force': must be 'position' \(home is the program's"),
        ({"type": "drive", "file": "x.csv", "mode": "force"},
         r"\(drive\): mode = 'force': must be 'position' \(a drive file is a position series"),
        ({"type": "repeat", "count": 2, "mode": "force", "segments": [{"type": "hold", "seconds": 1.0}]},
         r"\(repeat\): unknown key 'mode'"),
        ({"type": "ramp", "to": 2e7, "velocity": 100.0, "mode": "force"},
         r"\(ramp, force\): to = 20000000\.0: must be less than or equal to 10000000 \[N\]"),
        ({"type": "ramp", "to": 100.0, "velocity": math.inf, "mode": "force"},
         r"\(ramp, force\): velocity = inf: must be a finite number \[N/s\]"),
        ({"type": "ramp", "to": math.nan, "velocity": 100.0, "mode": "force"},
         r"\(ramp, force\): to = nan: must be a finite number \[N\]"),
        ({"type": "sine", "amplitude": 1e30, "frequency": 1.0, "cycles": 3, "mode": "force", "offset": 0.0},
         r"\(sine, force\): amplitude = 1e\+30: must be less than or equal to 10000000 \[N\]"),
        ({"type": "multisine", "components": [[1e9, 1.0]], "seconds": 1.0, "mode": "force", "offset": 0.0},
         r"\(multisine, force\): components\[0\] = \[1000000000\.0, 1\.0\]: expected \[amplitude N"),
        ({"type": "ramp", "to": 100.0, "velocity": 10.0, "mode": "force", "acceleration": [1, [2]]},
         r"\(ramp, force\): acceleration = \[1, \[2\]\]"),
    ],
)  # fmt: skip
def test_hostile_force_segments_are_refused_naming_the_segment_and_the_key(segment: dict[str, Any], message: str) -> None:
    segs = copy.deepcopy(SEGMENTS)
    segs[3] = segment
    with pytest.raises(ProgramError, match=message) as err:
        program_from_dict(_raw(segs))
    assert "Traceback" not in str(err.value)


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=200, deadline=None)
@given(mode=_JSON | st.sampled_from(["position", "force"]), to=_JSON, rate=_JSON | st.floats(0.0, 1e8))
def test_any_value_of_the_new_keys_is_a_program_or_a_program_error(mode: Any, to: Any, rate: Any) -> None:
    segs = copy.deepcopy(SEGMENTS)
    segs[3].update(mode=mode, to=to)
    try:
        program = program_from_dict(_raw(segs, force_rate=rate))
        program.compile(start=0.0, rate=1000.0)
    except ProgramError as err:
        assert str(err).startswith("<program>:") and "Traceback" not in str(err)


def test_a_program_that_begins_in_force_control_enters_it_from_the_measured_force_on_the_first_cycle() -> None:
    """From READY the first controlled cycle is the force law's (reset at the measured force and a null
    command), and the mode event is told on the rare path after it."""
    segs = [
        {"type": "hold", "seconds": 0.3, "mode": "force"},
        {"type": "ramp", "to": 800.0, "velocity": 1000.0, "mode": "force"},
        {"type": "hold", "seconds": 0.5, "mode": "force"},
        {"type": "hold", "seconds": 0.3},
        {"type": "ramp", "to": 0.0, "velocity": 0.005},
    ]
    log = Log()
    run = _play(_raw(segs), log)
    assert run.report.fault == "NONE", run.report.reason
    rows = run.rows
    first = int(np.flatnonzero(rows["enable"])[0])  # the first cycle the law commands the valve
    assert np.isfinite(rows["fd"][first]) and not np.isfinite(rows["yd"][first])  # the force law from the first
    modes = [e for e in log.events if e["event"] == "mode"]
    assert [(e["mode"], e["segment"]) for e in modes] == [("force", 1), ("position", 4)], modes
    assert modes[0]["cycle"] <= first + 1
    f = np.array(log.f)
    held = f[np.flatnonzero(np.array(log.force))[-1] - 400 : np.flatnonzero(np.array(log.force))[-1] - 20]
    assert abs(held.mean() - 800.0) < 10.0
    assert run.daemon.motion.done


def test_from_holding_a_program_changes_mode_and_comes_back_to_holding_in_position_control() -> None:
    """With the hydraulics switched by hand the loop holds (HOLDING) before and after the program: ``start``
    there plays it with its changes of mode, its end holds at home in position control, and ``mode force``
    works there again as before the program."""
    from tests.test_force_mode import Script, holding

    cfg = force_rig()
    ref = _checked(cfg, _raw())
    events: list[dict[str, Any]] = []

    def started(d: Daemon, since: int) -> bool:
        if not d.operator.listeners:
            d.operator.listeners.append(events.append)
        return d.op_state() is OpState.HOLDING and since >= 300

    script = Script(
        [
            ("on", lambda d, s: d.op_state() is OpState.READY and s > 50, Command.HYDRAULICS, "on"),
            ("start", started, Command.START, None),
            ("force", holding(300), Command.MODE, "force"),
            ("position", holding(300), Command.MODE, "position"),
        ],
        tail=200,
    )
    run = run_sim(cfg, on_cycle=script, mailbox=Mailbox(), armed=ProgramRun("modes", ref, source="test"))
    assert run.report.fault == "NONE", run.report.reason
    replies = {k: r.reply for k, (_, r) in script.sent.items()}
    assert all(r is not None and r.accepted for r in replies.values()), replies
    modes = [(e["mode"], e["segment"]) for e in events if e["event"] == "mode"]
    assert modes == [("force", 3), ("position", 6)], modes
    force = np.array(script.force)
    start, after = script.sent["start"][0], script.sent["force"][0]
    assert force[start:after].any() and not force[after - 250 : after + 1].any()  # back in position, at home
    assert run.daemon.motion.completed == 1 and not run.daemon.motion.modal


def test_a_force_segment_reached_without_a_valid_load_cell_sample_stops_the_program_in_position_control() -> None:
    from types import SimpleNamespace

    class NoCell(Log):
        def __call__(self, d: Daemon, now: int) -> None:
            if d.ring.written == 1000:  # before segment 3: the cell the change of mode reads has no sample
                d.motion.load_cell = SimpleNamespace(has_sample=False, age_ns=0, sensor=0, f=math.nan)
            super().__call__(d, now)

    log = NoCell()
    run = _play(_raw(), log)
    assert run.report.fault == "NONE", run.report.reason
    assert not any(log.force) and run.daemon.motion.stopped and log.op[-1] == "READY"
    said = [e["reason"] for e in log.events if e["event"] == "program" and "load-cell" in e["reason"]]
    assert said and said[0].startswith("segment 3 of 7 (segments[2] (hold)) is a force segment and there is no valid")
    assert not [e for e in log.events if e["event"] == "mode"]


@pytest.mark.parametrize("before", [30, 2])
def test_a_stop_just_before_a_force_segment_brakes_in_position_control_and_goes_home(before: int) -> None:
    """A stop ``before`` cycles ahead of the change to force control: braking along the path would run on into
    the force segment's newtons; the brake is from the position reference's state instead."""
    probe = Log()
    _play(_raw(), probe)
    to_f = int(np.flatnonzero(probe.force)[0])
    log = Log(then=(lambda lg: len(lg.force) == to_f - before, Command.STOP))
    run = _play(_raw(), log)
    assert log.sent is not None and log.sent.reply.accepted, log.sent.reply
    assert run.report.fault == "NONE", run.report.reason
    assert not any(log.force) and run.daemon.motion.stopped and log.op[-1] == "READY"
    yd = run.rows["yd"][np.isfinite(run.rows["yd"])]
    assert np.abs(yd).max() < 0.002 and abs(yd[-1]) < 1e-9  # never a force taken for a position


def test_a_hold_just_before_a_force_segment_changes_mode_where_its_brake_crosses_and_resumes_in_force() -> None:
    probe = Log()
    _play(_raw(), probe)
    to_f = int(np.flatnonzero(probe.force)[0])
    sent: dict[str, Any] = {}

    class HoldResume(Log):
        def __call__(self, d: Daemon, now: int) -> None:
            super().__call__(d, now)
            n = len(self.force)
            if n == to_f - 2:
                sent["hold"] = operator_says(d, Command.HOLD)
            if n == to_f + 500:
                sent["resume"] = operator_says(d, Command.RESUME)

    log = HoldResume()
    run = _play(_raw(), log)
    assert run.report.fault == "NONE", run.report.reason
    assert sent["hold"].reply.accepted and sent["resume"].reply.accepted
    modes = [(e["mode"], e["segment"]) for e in log.events if e["event"] == "mode"]
    assert modes == [("force", 3), ("position", 6)], modes
    assert run.daemon.motion.done and np.nanmax(np.abs(run.rows["yd"])) < 0.003


# -- a test interrupted in a force segment and resumed there ----------------------------------------------------

RESUME_FORCE = """\
[program]
name = "force fatigue"
home = 0.0
stop_velocity = 0.005
acceleration = 0.05

[[segments]]
type = "ramp"
to = 0.0015
velocity = 0.005

[[segments]]
type = "hold"
seconds = 0.3
mode = "force"

[[segments]]
type = "ramp"
to = 1500.0
velocity = 1000.0
mode = "force"

[[segments]]
type = "sine"
amplitude = 300.0
frequency = 2.0
cycles = 20
offset = 1500.0
mode = "force"

  [[segments.events]]
  cycles = 3
  action = "mark"
  name = "three"

  [[segments.events]]
  cycles = 12
  action = "mark"
  name = "twelve"

[[segments]]
type = "hold"
seconds = 0.3

[[segments]]
type = "ramp"
to = 0.0
velocity = 0.005
"""


class _ResumeInForce:
    """The operator: start at the first READY, (the fault trips it), reset once the sensor is back, then
    ``resume-test`` with the interrupted run's record from where the actuator is; the rows' mode per cycle."""

    def __init__(self, tmp: Path, checker: Any, path: str) -> None:
        self.runs = tmp / "runs"
        self.runs.mkdir()
        self.checker, self.path, self.step, self.faulted_at = checker, path, "start", -1
        self.replies: dict[str, Any] = {}
        self.first_record: Path | None = None
        self.force: list[bool] = []
        self.resumed_at = -1

    def __call__(self, d: Daemon, _now: int) -> None:
        from hild.app.resume import Resumer
        from hild.app.runrecord import RunRecorder

        n = d.ticker.cycles
        self.force.append(d.motion.force)
        op = d.op_state()
        if self.step == "start" and op is OpState.READY:
            d.runs = RunRecorder(d.cfg, d.ring, self.runs)
            self.replies["start"] = operator_says(d, Command.START, self.checker(self.path, 0.0))
            self.step = "running"
        elif self.step == "running" and op is OpState.FAULT:
            self.step, self.faulted_at = "faulted", n
        elif self.step == "faulted" and n == self.faulted_at + 500:
            self.replies["reset"] = operator_says(d, Command.RESET)
            self.step = "reset"
        elif self.step == "reset" and op in (OpState.READY, OpState.HOLDING) and d.operator.last_status:
            assert d.runs is not None
            d.runs.close()
            [self.first_record] = d.runs.written
            d.runs = RunRecorder(d.cfg, d.ring, self.runs)
            rest = Resumer(self.runs, self.checker)(self.first_record.stem, d.driver.measurement.position.y)
            self.replies["resume-test"] = operator_says(d, Command.RESUME_TEST, rest)
            self.step, self.resumed_at = "resumed", len(self.force)
        if d.ring.written > 40_000:
            d.request_stop()


def test_a_test_interrupted_in_a_force_sine_resumes_in_force_control_and_ends_with_its_programmed_count(
    tmp_path: Path,
) -> None:
    """The position sensor goes silent in the 20-cycle force sine: POSITION_STALE trips it; after a reset,
    ``resume-test`` plays the cycles left in force control, entered from the measured force at the program's
    force rate (no position ramp toward a value in newtons), then the rest in position control and home. One test
    over two runs, the programmed total at the end, the force tracked in the resumed cycles; the sine's count
    events on the segment's count: "three" in the first run only, "twelve" in the second, at cycle 12."""
    import json

    from hild.model.program import load_program
    from hild.model.scenario import FaultSpec, load_scenario

    path = tmp_path / "force-fatigue.toml"
    path.write_text(RESUME_FORCE)
    cfg = force_rig(hydraulics={"mode": "always"}, reference={"autostart": False})

    def checker(name: str, start: float, resume: Any = None) -> ProgramRun:
        prog = load_program(name)
        ref = prog.compile(start, cfg.loop.rate)
        check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate,
                      force_limits(cfg))  # fmt: skip
        return ProgramRun(prog.name, ref, source=name, file=Path(name).read_bytes())

    script = _ResumeInForce(tmp_path, checker, str(path))
    fault = FaultSpec("silent", "position", at=5.0, duration=0.2)  # in the sine (about 2.5 s to 12.5 s)
    scenario = load_scenario(cfg.sim.scenario).with_overrides(faults=(fault,))
    run = run_sim(cfg, scenario=scenario, on_cycle=script, mailbox=Mailbox(), stop_when_done=True)
    assert run.daemon.runs is not None
    run.daemon.runs.close()
    assert all(r.reply is not None and r.reply.accepted for r in script.replies.values()), {
        k: r.reply for k, r in script.replies.items()}
    assert script.first_record is not None
    [second_path] = run.daemon.runs.written
    first, second = (json.loads(p.read_text()) for p in (script.first_record, second_path))
    assert first["outcome"] == "fault" and "position sample" in first["reason"]
    assert second["outcome"] == "done", second["reason"]
    assert first["test"]["id"] == second["test"]["id"]
    k = first["counters"]["total_cycles"]
    assert 1 <= k < 20 and second["counters"]["cycles_start"] == k and second["counters"]["total_cycles"] == 20
    rows = run.rows
    after = rows[script.resumed_at :]
    sine = after[after["segment"] == 4]
    assert sine.size > 0.9 * (20 - k) * 500  # the cycles left, at 2 Hz and 1 kHz
    # in force control (the row's yd NaN, its fd the reference) from the resume's next cycle all through the
    # resumed sine, and back in position control after it
    in_force = np.isnan(after["yd"]) & np.isfinite(after["fd"])
    assert in_force[after["segment"] == 4][2:].all() and not in_force[-1]
    assert any(script.force[script.resumed_at :]) and not script.force[-1]
    # the position never ran toward a force value: it stays near the specimen's 1.5 mm (1000 N/mm)
    assert float(np.nanmax(np.abs(after["y"]))) < 0.004
    settled = sine[sine["cycle_count"] >= k + 2]
    err = np.abs(settled["force"] - settled["fd"])
    assert float(np.mean(err)) < 0.1 * 300.0, float(np.mean(err))  # tracked: mean |e| under 10 % of the amplitude
    from tests.report_support import read_both

    marks = [read_both(p.with_name(p.name[: -len(".json")] + ".events.parquet")) for p in (script.first_record,
                                                                                          second_path)]  # fmt: skip
    assert [[n for n in m["name"] if n] for m in marks] == [["three"], ["twelve"]]
    twelve = marks[1]["cycle"][marks[1]["name"].index("twelve")]
    assert twelve == 12, twelve  # the test's count when it fired
    _note("resume in a force sine", count_at_fault=k, mean_abs_e_N=float(np.mean(err)),
          max_abs_y_mm=float(np.nanmax(np.abs(after["y"]))) * 1e3)
