"""A program's events in the run archive (``<stem>.events.parquet``: each event that fired, each detector trip),
captures triggered by an event of a name or condition, and the ``input`` condition (a rig I/O node's input in
a state), through the daemon on the simulated clock; the new keys' hostile corpus."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.app.runrecord import EVENT_COLUMNS, RunRecorder
from hild.daemon.commands import Mailbox
from hild.daemon.interlocks import station_input
from hild.daemon.loop import Daemon
from hild.daemon.operation import ProgramRun
from hild.errors import ProgramError
from hild.model.program import program_from_dict
from hild.model.program_check import check_program, program_limits
from hild.model.scenario import FaultSpec, Noise, RigIoSpec, Scenario, load_scenario
from tests.daemon_support import run_sim, sim_config
from tests.emu_support import variant
from tests.report_support import read_both

pytest.importorskip("pyarrow")

A, F = 0.0005, 10.0  # a 0.5 mm sine at 10 Hz (PID on the realistic plant)
GUARD_OPEN_S, GUARD_OPEN_FOR = 2.0, 0.5  # the guard opens at 2 s of the emulator's time, for 0.5 s


def _station_scenario(faults: tuple[FaultSpec, ...] = ()) -> Scenario:
    """The realistic plant, noise off, with a rig I/O node sending RIG_IO (all contacts closed but by faults)."""
    return variant(load_scenario("realistic"), noise=Noise(position=0.0, input=0.0, pressure=0.0), faults=faults,
                   rig_io=RigIoSpec())  # fmt: skip


def _program(events: list[dict[str, Any]], acquisition: dict[str, Any] | None = None) -> dict[str, Any]:
    raw: dict[str, Any] = {
        "program": {"name": "events"},
        "segments": [
            {"type": "hold", "seconds": 0.5},
            {"type": "sine", "amplitude": A, "frequency": F, "cycles": 30, "events": events},
            {"type": "hold", "seconds": 0.3},
        ],
    }
    if acquisition is not None:
        raw["acquisition"] = acquisition
    return raw


def _record(
    tmp_path: Path, raw: dict[str, Any], *, scenario: Scenario, detectors: list[dict[str, Any]] | None = None,
    interlocks: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], Path, list[dict[str, Any]]]:
    """Play ``raw`` from the first READY to home with a run recorder; the record's JSON, its stem's path and the
    events the listeners got."""
    import json

    cfg = sim_config(loop={"duration": 0.0}, control={"controller": "pid"}, interlocks=interlocks or {})
    if detectors is not None:
        from tests.test_detector_actions import det_config

        base = det_config(detectors, duration=0.0)
        cfg = dataclasses.replace(base, control=cfg.control, interlocks=cfg.interlocks)
    program = program_from_dict(raw)
    ref = program.compile(start=0.0, rate=cfg.loop.rate)
    check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate)
    runs = tmp_path / "runs"
    runs.mkdir()
    heard: list[dict[str, Any]] = []

    def hook(daemon: Daemon, now_ns: int) -> None:
        if daemon.runs is None:
            daemon.runs = RunRecorder(daemon.cfg, daemon.ring, runs)
            daemon.operator.listeners.append(heard.append)

    # spy=False: no copy kept of each valve command frame, none is looked at (the record and the listeners are)
    run = run_sim(cfg, scenario=scenario, on_cycle=hook, mailbox=Mailbox(), stop_when_done=True, spy=False,
                  armed=ProgramRun("events", ref, source="test", acquisition=program.acquisition))  # fmt: skip
    assert run.daemon.runs is not None
    run.daemon.runs.close()  # the record written (a join)
    (path,) = run.daemon.runs.written
    return json.loads(path.read_text()), path.with_suffix(""), heard


def test_the_run_archive_has_each_event_that_fired_and_each_detector_trip_and_captures_around_a_named_one(
    tmp_path: Path,
) -> None:
    """A mark at 10 cycles (named ``ten``), a mark on a detector's trip (at 0.4 mm), captures around ``ten``:
    the events table has both program events with their segment, cycles and reason, and the detector's trip
    and clear; the capture is the window around the loop cycle of the mark."""
    det = [{"name": "near-peak", "signal": "position", "upper": 0.0004, "action": "indicate"}]
    events = [
        {"cycles": 10, "action": "mark", "name": "ten"},
        {"detector": "near-peak", "action": "mark", "name": "near"},
    ]
    acq = {"captures": {"on": "event", "event": "ten", "pre": 0.05, "post": 0.1}}
    doc, stem, heard = _record(tmp_path, _program(events, acq), scenario=_station_scenario(), detectors=det)
    name = stem.name
    assert f"{name}.events.parquet" in doc["files"] and doc["events"]["dropped"] == 0
    got = read_both(stem.with_name(f"{name}.events.parquet"))
    assert tuple(got) == EVENT_COLUMNS and doc["events"]["rows"] == len(got["t"])
    rows = list(zip(*(got[k] for k in EVENT_COLUMNS), strict=True))
    program = [dict(zip(EVENT_COLUMNS, r, strict=True)) for r in rows if r[5] == "program"]
    assert [(e["name"], e["condition"], e["action"]) for e in program] == [
        ("near", "detector", "mark"), ("ten", "cycles", "mark"),
    ] or [(e["name"], e["condition"], e["action"]) for e in program] == [
        ("ten", "cycles", "mark"), ("near", "detector", "mark"),
    ]
    ten = next(e for e in program if e["name"] == "ten")
    assert ten["segment"] == 2 and "10 cycles played" in ten["reason"] and ten["segment_cycle"] >= 1
    heard_ten = next(e for e in heard if e["event"] == "mark" and e.get("event_name") == "ten")
    assert ten["loop_cycle"] == heard_ten["cycle"] and ten["t"] == pytest.approx(heard_ten["t_s"], abs=1e-3)
    import pyarrow.parquet as pq

    rows_t = pq.read_table(str(stem.with_name(f"{name}.rows.parquet")), columns=["cycle", "t"]).to_pydict()
    assert ten["t"] == pytest.approx(rows_t["t"][rows_t["cycle"].index(ten["loop_cycle"])], abs=1e-6)  # its row's t
    assert 9 <= ten["cycle"] - doc["counters"]["cycles_start"] <= 11  # the test's count at the mark
    trips = [dict(zip(EVENT_COLUMNS, r, strict=True)) for r in rows if r[5] == "detector"]
    assert trips and trips[0]["name"] == "near-peak" and trips[0]["condition"] == "tripped"
    assert trips[0]["action"] == "indicate" and "near-peak" in trips[0]["reason"]
    assert [e["condition"] for e in trips] == ["tripped"]  # latched: tripped once, until a reset
    assert got["t"] == sorted(got["t"]) and got["loop_cycle"] == sorted(got["loop_cycle"])
    # the capture: around the mark's loop cycle, named after it
    cap = read_both(stem.with_name(f"{name}.captures.parquet"))
    assert set(cap["trigger"]) == {"event ten"} and set(cap["trigger_cycle"]) == {ten["loop_cycle"]}
    t_at = cap["t"][cap["cycle"].index(ten["loop_cycle"])]
    assert cap["t"][0] == pytest.approx(t_at - 0.05, abs=1.5e-3)
    assert cap["t"][-1] == pytest.approx(t_at + 0.1, abs=1.5e-3)


def test_a_capture_on_a_condition_takes_every_event_of_it_and_none_without_an_event_that_fired(tmp_path: Path) -> None:
    """``event = "cycles"``: both count events of the segment trigger a capture each; the stop at 25 cycles ends
    the sine, so an event at 28 never fires and captures nothing."""
    events = [
        {"cycles": 5, "action": "mark", "name": "five"},
        {"cycles": 12, "action": "mark"},
        {"cycles": 25, "action": "end", "name": "over"},
        {"cycles": 28, "action": "mark", "name": "never"},
    ]
    acq = {"captures": {"on": "event", "event": "cycles", "pre": 0.0, "post": 0.01}}
    doc, stem, _ = _record(tmp_path, _program(events, acq), scenario=_station_scenario())
    cap = read_both(stem.with_name(f"{stem.name}.captures.parquet"))
    assert list(dict.fromkeys(cap["trigger"])) == ["event five", "event cycles", "event over"]
    got = read_both(stem.with_name(f"{stem.name}.events.parquet"))
    assert got["name"] == ["five", "", "over"] and got["action"] == ["mark", "mark", "end"]
    assert doc["outcome"] == "done"


def test_a_run_stopped_by_an_event_names_the_event_in_its_record_s_reason(tmp_path: Path) -> None:
    """The outcome "stopped" and the reason: which event stopped it, and why, before how the run ended."""
    doc, _, _ = _record(tmp_path, _program([{"cycles": 6, "action": "stop", "name": "enough"}]),
                        scenario=_station_scenario())  # fmt: skip
    assert doc["outcome"] == "stopped"
    assert doc["reason"].startswith("event 'enough': 6 cycles played (event at 6); "), doc["reason"]
    assert doc["reason"].endswith("program done"), doc["reason"]  # then how it ended: at home


def test_input_events_fire_on_the_guard_opening_and_on_its_change_back_and_go_to_the_archive(tmp_path: Path) -> None:
    """The emulated I/O node opens the guard at 2 s for 0.5 s ([interlocks] guard = refuse_start: the config
    reads the node, a running program is not held): ``state = "open"`` fires at the first measured cycle after
    it opened, ``edge`` to closed at the first after it closed (not at the start, where it was closed already),
    and the e-stop's closed state at the first counted cycle."""
    guard = FaultSpec(kind="guard_open", target="rig_io", at=GUARD_OPEN_S, duration=GUARD_OPEN_FOR)
    events = [
        {"input": "guard", "state": "open", "action": "mark", "name": "door"},
        {"input": "guard", "state": "closed", "edge": True, "action": "mark", "name": "door shut"},
        {"input": "estop", "state": "closed", "action": "mark", "name": "chain"},
        {"input": "spare2", "state": "closed", "action": "stop", "name": "spare"},  # never: the spares read 0
    ]
    doc, stem, heard = _record(tmp_path, _program(events), scenario=_station_scenario((guard,)),
                               interlocks={"guard": "refuse_start"})  # fmt: skip
    got = read_both(stem.with_name(f"{stem.name}.events.parquet"))
    by = {n: (t, c, r) for n, t, c, r in zip(got["name"], got["t"], got["condition"], got["reason"], strict=True)}
    assert set(by) == {"door", "door shut", "chain"} and {c for _, c, _ in by.values()} == {"input"}
    t_open, t_shut, t_chain = by["door"][0], by["door shut"][0], by["chain"][0]
    # the emulator's time is the run's (lock-step from the same start): within a cycle (0.1 s) after each change
    assert GUARD_OPEN_S < t_open <= GUARD_OPEN_S + 1.0 / F + 0.02, t_open
    assert GUARD_OPEN_S + GUARD_OPEN_FOR < t_shut <= GUARD_OPEN_S + GUARD_OPEN_FOR + 1.0 / F + 0.02, t_shut
    assert t_chain < t_open and "input estop closed" in by["chain"][2]
    assert "input guard closed (from open)" in by["door shut"][2]
    assert doc["outcome"] == "done"  # the spare input never closed: no stop
    assert [e for e in heard if e["event"] == "mark" and e.get("condition") == "input"]


def test_without_a_valid_fresh_frame_an_input_is_not_known_and_no_input_event_fires(tmp_path: Path) -> None:
    """No RIG_IO frame at all (the scenario has no I/O node): every input reads as not known (-1); neither an
    "open" nor a "closed" event fires (a missing node is not an open contact to a program's event)."""
    events = [
        {"input": "guard", "state": "open", "action": "stop"},
        {"input": "guard", "state": "closed", "action": "stop"},
    ]
    plain = variant(load_scenario("realistic"), noise=Noise(position=0.0, input=0.0, pressure=0.0))
    doc, stem, _ = _record(tmp_path, _program(events), scenario=plain)  # the loop's own check is left out here
    got = read_both(stem.with_name(f"{stem.name}.events.parquet"))
    assert got["name"] == [] and doc["events"]["rows"] == 0 and doc["outcome"] == "done"


class _IO:
    def __init__(self, **kw: Any) -> None:
        self.valid, self.age_ns, self.sensor = True, 0, 0
        self.estop_closed = self.guard_closed = self.hpu_ready = 1
        self.spare = 0
        self.__dict__.update(kw)


@pytest.mark.parametrize(
    ("name", "io", "expected"),
    [
        ("estop", _IO(), 1), ("estop", _IO(estop_closed=0), 0), ("guard", _IO(guard_closed=0), 0),
        ("hpu_ready", _IO(hpu_ready=0), 0), ("spare0", _IO(spare=0b0001), 1), ("spare1", _IO(spare=0b0001), 0),
        ("spare3", _IO(spare=0b1000), 1), ("spare2", _IO(spare=0b1011), 0),
        ("guard", _IO(valid=False), -1), ("guard", _IO(age_ns=50_000_001), -1), ("guard", _IO(age_ns=50_000_000), 1),
        ("guard", _IO(sensor=1), -1), ("guard", _IO(guard_closed=math.nan), -1), ("guard", _IO(guard_closed=7), 0),
        ("guard", _IO(guard_closed="1"), -1), ("bogus", _IO(), -1), ("", _IO(), -1), ("estop", object(), -1),
    ],
)
def test_an_input_reads_closed_open_or_not_known(name: str, io: Any, expected: int) -> None:
    assert station_input(name, io, 50_000_000) == expected


# -- the load-time checks and the hostile corpus ------------------------------------------------------------------

BAD_INPUT: list[tuple[dict[str, Any], str]] = [
    ({"input": "door", "state": "open"}, r"events\[0\]: input = 'door': must be 'estop', 'guard', 'hpu_ready'"),
    ({"input": "", "state": "open"}, r"events\[0\]: input = '': must be 'estop'"),
    ({"input": "x" * 100_000, "state": "open"}, r"input = 'xxxx.*\(100000 characters\): must be 'estop'"),
    ({"input": 1, "state": "open"}, r"events\[0\]: input = 1: must be 'estop'"),
    ({"input": ["guard"], "state": "open"}, r"events\[0\]: input = \['guard'\]: must be 'estop'"),
    ({"input": {"a": {"b": [1]}}, "state": "open"}, r"events\[0\]: input = \{'a': \{'b': \[1\]\}\}: must be"),
    ({"input": math.nan, "state": "open"}, r"events\[0\]: input = nan: must be 'estop'"),
    ({"input": "GUARD", "state": "open"}, r"input = 'GUARD': must be 'estop'"),
    ({"input": "guard"}, r"events\[0\]: an input event takes `input` and `state`"),
    ({"state": "open"}, r"events\[0\]: give exactly one condition .*given: none"),
    ({"cycles": 3, "state": "open"}, r"an input event takes `input` and `state`.*only an input event does"),
    ({"input": "guard", "state": "ajar"}, r"events\[0\]: state = 'ajar': must be 'open' or 'closed'"),
    ({"input": "guard", "state": 1}, r"events\[0\]: state = 1: must be 'open' or 'closed'"),
    ({"input": "guard", "state": True}, r"events\[0\]: state = True: must be 'open' or 'closed'"),
    ({"input": "guard", "state": "y" * 10_000}, r"state = 'yyyy.*\(10000 characters\): must be 'open' or"),
    ({"input": "guard", "state": [["open"]]}, r"events\[0\]: state = \[\['open'\]\]: must be 'open' or"),
    ({"input": "guard", "state": "open", "edge": "yes"}, r"events\[0\]: edge = 'yes': must be a valid boolean"),
    ({"input": "guard", "state": "open", "edge": 2}, r"events\[0\]: edge = 2: must be a valid boolean"),
    ({"input": "guard", "state": "open", "edge": math.inf}, r"events\[0\]: edge = inf: must be a valid boolean"),
    ({"input": "guard", "state": "open", "edge": {"a": 1}}, r"events\[0\]: edge = \{'a': 1\}: must be a valid"),
    ({"cycles": 3, "edge": True}, r"edge = true is an input event's"),
    ({"input": "guard", "state": "open", "cycles": 3}, r"give exactly one condition .*given: cycles, input"),
    ({"input": "guard", "state": "open", "detector": "d"}, r"given: detector, input"),
    ({"input": "guard", "state": "open", "bogus": 1}, r"events\[0\]: unknown key 'bogus' \(known keys here: action"),
]


@pytest.mark.parametrize(("event", "message"), BAD_INPUT, ids=[str(i) for i in range(len(BAD_INPUT))])
def test_hostile_input_events_are_refused_naming_the_segment_and_the_key(event: dict[str, Any], message: str) -> None:
    import re

    raw = _program([{"action": "mark", **event}])
    with pytest.raises(ProgramError) as err:
        program_from_dict(raw)
    text = str(err.value)
    assert re.search(r"segments\[1\] \(sine\)\.events\[0\]", text) and re.search(message, text), text
    assert len(text) < 1000 and "Traceback" not in text


def test_garbage_in_every_input_key_is_a_program_error_naming_the_event() -> None:
    good = _program([{"input": "guard", "state": "open", "edge": True, "action": "mark"}])
    program_from_dict(good)
    garbage: list[Any] = [None, "", "x" * 100_000, [], {}, [[[[[]]]]], {"a": {"b": {"c": {}}}}, math.nan, -math.inf,
                          10**400, -1, 0, 1.5, 1e308]  # fmt: skip
    for key in ("input", "state", "edge"):
        for value in garbage:
            raw = copy.deepcopy(good)
            raw["segments"][1]["events"][0][key] = value
            try:
                program_from_dict(raw)
            except ProgramError as err:
                assert "segments[1] (sine).events[0]" in str(err) and len(str(err)) < 1000
            else:
                assert key == "edge" and value == 0  # false: a level event


def _write(tmp_path: Path, events: str, acquisition: str = "") -> Path:
    path = tmp_path / "inputs.toml"
    path.write_text(
        '[program]\nname = "inputs"\n[[segments]]\ntype = "hold"\nseconds = 0.2\n'
        f'[[segments]]\ntype = "sine"\namplitude = {A}\nfrequency = {F}\ncycles = 5\n{events}{acquisition}'
    )
    return path


def test_an_input_event_on_a_config_that_reads_no_rig_io_node_is_refused_at_load(tmp_path: Path) -> None:
    """The shipped sim config reads no I/O node (no e-stop, guard ignored): a program watching the guard is
    refused by the checking process, naming the event and the input; with [interlocks] guard set it loads."""
    from hild.app import programs
    from hild.app.programs import checked_program

    path = _write(tmp_path, '  [[segments.events]]\n  input = "guard"\n  state = "open"\n  action = "hold"\n')
    try:
        with pytest.raises(ProgramError) as err:
            checked_program(sim_config(), str(path), start=0.0, folders=(tmp_path, tmp_path))
        assert "segments[1] (sine).events[0]: input = 'guard': this config reads no rig I/O node" in str(err.value)
        ok = checked_program(sim_config(interlocks={"guard": "refuse_start"}), str(path), start=0.0,
                             folders=(tmp_path, tmp_path))  # fmt: skip
        assert ok.name == "inputs"
    finally:
        programs.close_worker()


def test_a_capture_on_an_event_the_program_does_not_have_is_refused_naming_its_events() -> None:
    raw = _program([{"cycles": 3, "action": "mark", "name": "three"}], {"captures": {"on": "event", "event": "four"}})
    with pytest.raises(ProgramError, match=r"captures: event = 'four': no event of the program has this name or "
                                           r"condition \(its events: cycles, three\)"):  # fmt: skip
        program_from_dict(raw)
    raw["acquisition"]["captures"]["event"] = "cycles"
    assert program_from_dict(raw).acquisition.captures.event == "cycles"  # type: ignore[union-attr]


def test_the_events_table_of_many_records_keeps_its_bound_and_cuts_long_text() -> None:
    from hild.app.runrecord import MAX_EVENT_TEXT, events_table

    table = events_table([(0.5, 10, 3, 2, 1, "program", "n" * 10_000, "cycles", "mark", "r" * 10_000)])
    assert table.num_rows == 1 and len(table.column("name")[0].as_py()) == MAX_EVENT_TEXT
    empty = events_table([])
    assert empty.num_rows == 0 and tuple(empty.column_names) == EVENT_COLUMNS
    assert str(empty.schema.field("t").type) == "double" and str(empty.schema.field("reason").type) == "string"
    assert np.asarray(table.column("loop_cycle")).dtype == np.int64


# -- more of the committed keys' hostile corpus, and the tables' readers -------------------------------------------

BAD_CAPTURE: list[tuple[dict[str, Any], str]] = [
    ({"pre": math.nan}, r"acquisition\.captures: pre = nan: must be a finite number"),
    ({"post": -math.inf}, r"acquisition\.captures: post = -inf: must be a finite number"),
    ({"pre": math.inf, "post": math.inf}, r"captures: pre = inf: must be a finite number"),
    ({"pre": 1e308}, r"captures: pre = 1e\+308: must be less than or equal to 60 \[s\]"),
    ({"post": 10**400}, r"captures: post = 1000000000.*: must be"),
    ({"post": 60.000001}, r"captures: post = 60\.000001: must be less than or equal to 60 \[s\]"),
    ({"pre": -1e-9}, r"captures: pre = -1e-09: must be greater than or equal to 0"),
    ({"pre": "0.1"}, r"captures: pre = '0\.1': must be a valid number"),
    ({"post": [0.1]}, r"captures: post = \[0\.1\]: must be a valid number"),
    ({"post": {"s": 0.1}}, r"captures: post = \{'s': 0\.1\}: must be a valid number"),
    ({"event": "TEN"}, r"captures: event = 'TEN': no event of the program has this name or condition \(its events: "
                       r"cycles, ten\)"),
    ({"event": "ten "}, r"captures: event = 'ten ': no event of the program"),
    ({"event": "input"}, r"captures: event = 'input': no event of the program"),  # a condition it does not watch
    ({"event": "e" * 65}, r"captures: event = 'eeee.*String should have at most 64 characters"),
    ({"event": None, "on": "fault", "pre": math.nan}, r"captures: pre = nan: must be a finite number"),
    ({"event": True}, r"captures: event = True: must be a valid string"),
    ({"event": 1.5}, r"captures: event = 1\.5: must be a valid string"),
    ({"on": ["event"]}, r"captures: on = \['event'\]: must be 'event' or 'fault'"),
    ({"on": None}, r"captures: on = a NoneType: must be 'event' or 'fault'"),
]


@pytest.mark.parametrize(("change", "message"), BAD_CAPTURE, ids=[str(i) for i in range(len(BAD_CAPTURE))])
def test_hostile_capture_windows_and_event_names_are_refused_naming_the_key(
    change: dict[str, Any], message: str
) -> None:
    import re

    captures = {"on": "event", "event": "ten", "pre": 0.1, "post": 0.2, **change}
    captures = {k: v for k, v in captures.items() if v is not None or k == "on"}
    raw = _program([{"cycles": 3, "action": "mark", "name": "ten"}], {"captures": captures})
    with pytest.raises(ProgramError) as err:
        program_from_dict(raw)
    text = str(err.value)
    assert re.search(message, text), text
    assert len(text) < 1000 and "Traceback" not in text


def test_a_capture_names_an_event_of_a_repeat_block_s_sine_by_its_name_or_condition() -> None:
    sine = {"type": "sine", "amplitude": A, "frequency": F, "cycles": 5,
            "events": [{"peak_drift": 2.0, "action": "stop", "name": "crack"}]}  # fmt: skip
    raw = {"program": {"name": "nested"}, "segments": [{"type": "repeat", "count": 2, "segments": [sine]}]}
    for name in ("crack", "peak_drift"):
        raw["acquisition"] = {"captures": {"on": "event", "event": name}}
        assert program_from_dict(raw).acquisition.captures.event == name  # type: ignore[union-attr]
    raw["acquisition"] = {"captures": {"on": "event", "event": "cycles"}}
    with pytest.raises(ProgramError, match=r"event = 'cycles': no event .*\(its events: crack, peak_drift\)"):
        program_from_dict(raw)


_ANY = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=70),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(captures=_ANY | st.dictionaries(st.sampled_from(["on", "event", "pre", "post", "x"]), _ANY, max_size=5))
def test_any_captures_table_is_a_program_with_a_checked_window_or_a_program_error(captures: Any) -> None:
    raw = _program([{"cycles": 3, "action": "mark", "name": "ten"}], {"captures": captures})
    try:
        program = program_from_dict(raw)
    except ProgramError as err:
        assert str(err).startswith("<program>:") and len(str(err)) < 2000
        return
    c = program.acquisition.captures
    if c is None:  # `captures` absent or null: no captures
        assert captures is None
        return
    assert c.on in ("event", "fault")
    assert all(isinstance(v, float) and math.isfinite(v) and 0.0 <= v <= 60.0 for v in (c.pre, c.post))
    assert c.event is None or (c.on == "event" and c.event in ("ten", "cycles"))


def test_an_input_event_anywhere_in_the_program_is_refused_without_an_io_node_naming_where_it_is() -> None:
    from hild.app.programs import input_events_refused

    events = [{"cycles": 2, "action": "mark"}, {"input": "spare3", "state": "closed", "action": "end"}]
    sine = {"type": "sine", "amplitude": A, "frequency": F, "cycles": 5, "events": events}
    segments = [{"type": "hold", "seconds": 0.1}, {"type": "repeat", "count": 2, "segments": [sine]}]
    raw = {"program": {"name": "nested"}, "segments": segments}
    program = program_from_dict(raw)
    with pytest.raises(ProgramError) as err:
        input_events_refused(program, False, "nested.toml")
    assert str(err.value).startswith(
        "nested.toml: segments[1] (repeat).segments[0] (sine).events[1]: input = 'spare3': this config reads no rig "
        "I/O node"
    )
    input_events_refused(program, True, "nested.toml")  # a config that reads it: loaded
    no_input = program_from_dict(_program([{"cycles": 2, "action": "mark"}]))
    input_events_refused(no_input, False, "p")  # no input event: nothing to refuse
    for interlocks, reads in (({}, False), ({"estop": True}, True), ({"guard": "hold"}, True),
                              ({"guard": "refuse_start"}, True), ({"guard": "ignore"}, False)):  # fmt: skip
        assert sim_config(interlocks=interlocks).interlocks.reads_rig_io is reads


def test_the_events_table_s_segment_and_cycle_columns_are_integers_to_any_parquet_reader(tmp_path: Path) -> None:
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    from hild.app.runrecord import events_table

    path = tmp_path / "x.events.parquet"
    records = [
        (1.25, 1250, 7, 2, 6, "program", "ten", "cycles", "mark", "r"),
        (2.5, 2500, 19, 3, 0, "detector", "d", "tripped", "hold", "r"),
    ]
    pq.write_table(events_table(records), str(path))
    table = ds.dataset(str(path), format="parquet").to_table(columns=["segment", "cycle", "loop_cycle", "name"])
    assert table.column("segment").to_pylist() == [2, 3] and table.column("cycle").to_pylist() == [7, 19]
    assert str(table.schema.field("segment").type) == "int32" and str(table.schema.field("cycle").type) == "int64"
    assert pq.read_metadata(str(path)).metadata[b"format"] == b"hild-events 1"
    got = read_both(path)  # by pyarrow, and by pandas where installed: the same
    assert got["segment"] == [2, 3] and got["name"] == ["ten", "d"]


def test_the_acquisition_process_leaves_out_any_target_that_is_not_a_pair_of_finite_numbers() -> None:
    from hild.app.acquisition import MAX_TARGETS, _targets

    good = {"2": [0.004, 0.0], "10": [1, -1]}
    assert _targets(good) == {2: (0.004, 0.0), 10: (1.0, -1.0)}
    bad_ones: list[Any] = [
        None, [], "x", {"-1": [1, 2]}, {"a": [1, 2]}, {"2": [math.nan, 0]}, {"2": [math.inf, 0]}, {"2": [1]},
        {"2": [1, 2, 3]}, {"2": ["1", 2]}, {"2": {"a": 1}}, {"2": [[1], 2]}, {"２": [1, 2]}, {"²": [1, 2]},
        {"2": [True, 0]}, {"9" * 5000: [1, 2]}, {"2": [10**400, 0]},
    ]  # fmt: skip
    for bad in bad_ones:
        assert _targets(bad) == {}, bad
    many = {str(k): [1.0, -1.0] for k in range(MAX_TARGETS + 50)}
    assert len(_targets(many)) == MAX_TARGETS
