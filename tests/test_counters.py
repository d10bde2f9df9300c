"""A test's cycle counters and its resumption at its count, on the simulated clock.

A program with cyclic segments (one in a repeat block) runs through the daemon; an injected fault (the position
sensor silent) trips it mid-segment; after a reset, ``resume-test`` with the interrupted run's record runs the
rest of the test from its count. The rows, the status, the events and the two run records carry the counters; the
two runs share one test id; one report over both ends with the programmed total."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hild.app.resume import Resumer
from hild.app.runrecord import RunRecorder
from hild.daemon.commands import Command, Mailbox, OpState
from hild.daemon.loop import Daemon
from hild.daemon.operation import ProgramRun
from hild.errors import RunRecordError
from hild.model.counts import Counts
from hild.model.program import load_program, program_from_dict
from hild.model.scenario import FaultSpec
from tests.daemon_support import operator_says, run_sim, sim_config

pytest.importorskip("pyarrow")

RATE = 1000.0
FATIGUE = """\
[program]
name = "fatigue"
home = 0.0
stop_velocity = 0.01
acceleration = 0.5

[[segments]]
type = "ramp"
to = 0.002
velocity = 0.01

[[segments]]
type = "sine"
amplitude = 0.002
frequency = 2.0
cycles = 20

[[segments]]
type = "repeat"
count = 2

  [[segments.segments]]
  type = "sine"
  amplitude = 0.001
  frequency = 4.0
  cycles = 4

  [[segments.segments]]
  type = "hold"
  seconds = 0.1

[[segments]]
type = "home"
"""
PROGRAMMED = 20 + 2 * 4


def _checker(name: str, start: float, resume: Any = None) -> ProgramRun:
    """The program compiled from ``start`` in this process (the daemon's checker also checks the envelope, and the
    rest from ``resume``)."""
    prog = load_program(name)
    ref = prog.compile(start, RATE)
    return ProgramRun(prog.name, ref, source=name, file=Path(name).read_bytes())


def test_counts_total_per_segment_and_per_block_play() -> None:
    ref = program_from_dict(_raw(), "<fatigue>").compile(0.0, RATE)
    c = ref.counts
    assert c.total == PROGRAMMED and c.segments[1] == (0, 20) and c.segments[2] == (20, 8)
    in_block = [i for i, s in enumerate(c.seg) if s == 3]
    assert [c.play[i] for i in in_block] == [1, 1, 2, 2] and {c.plays[i] for i in in_block} == {2}
    # the count from the pieces' own times, against the one the loop sums
    sine = next(i for i, p in enumerate(ref.pieces) if p.cycles == 20)
    t0 = ref.starts[sine]
    for k in (0, 1, 7, 19, 20):
        assert ref.count_at(t0 + k * 0.5 + 1e-6)["total_cycles"] == k
    second = ref.count_at(ref.starts[in_block[2]] + 0.25 * 2 + 1e-6)
    assert second | {"piece": 0} == second | {
        "total_cycles": 26, "segment": 3, "segment_cycles": 6, "segment_programmed": 8, "block_play": 2,
        "block_plays": 2, "block_cycles": 2, "piece": 0,
    }  # fmt: skip
    assert ref.count_at(ref.duration)["total_cycles"] == PROGRAMMED


def test_the_rest_of_a_test_counts_on_from_its_count_and_ends_with_the_programmed_total() -> None:
    ref = program_from_dict(_raw(), "<fatigue>").compile(0.0, RATE)
    sine = next(i for i, p in enumerate(ref.pieces) if p.cycles == 20)
    rest = ref.resumed(sine, 9, y=0.0035)
    assert rest.eval(0.0) == (0.0035, 0.0, 0.0, 0.0)  # from where the actuator is, at rest
    assert rest.count_at(0.0)["total_cycles"] == 9 and rest.count_at(rest.duration)["total_cycles"] == PROGRAMMED
    shaped = rest.pieces[1]
    assert shaped.cycles == 11 and math.isclose(shaped.duration, 11 * 0.5)
    # the position and its derivatives are continuous at every boundary of the rest too
    assert max(max(step) for *_, step in rest.boundary_steps()) < 1e-9
    for bad in ((sine, 21), (sine, -1), (len(ref.pieces), 0), (0, 5)):
        with pytest.raises(ValueError, match="not"):
            ref.resumed(*bad, y=0.0)
    assert isinstance(Counts.of(ref.pieces).per_segment(9), list)


def test_the_rest_of_a_compensated_sine_with_events_is_still_watched_and_a_force_sine_s_rest_is_in_force() -> None:
    """The shortened piece keeps what the whole one had besides its cycles: its mode, its per-cycle watch (the
    compensation table and the events, faded in over the shorter piece's own blend), its start position."""
    raw = _raw()
    raw["segments"][1]["compensate"] = True
    raw["segments"][1]["events"] = [{"cycles": 15, "action": "mark", "name": "fifteen"}]
    ref = program_from_dict(raw, "<fatigue>").compile(0.0, RATE)
    sine = next(i for i, p in enumerate(ref.pieces) if p.cycles == 20)
    rest = ref.resumed(sine, 19, y=0.0035)
    whole, shaped = ref.pieces[sine], rest.pieces[1]
    assert shaped.cycles == 1 and whole.cyclic is not None and shaped.cyclic is not None
    assert shaped.cyclic.compensation == whole.cyclic.compensation and shaped.cyclic.events == whole.cyclic.events
    assert shaped.cyclic.blend == pytest.approx(0.25 * 0.5) and whole.cyclic.blend > shaped.cyclic.blend
    assert rest.start_position == 0.0035

    forced = {"program": {"name": "f"}, "segments": [
        {"type": "ramp", "to": 0.0015, "velocity": 0.005},
        {"type": "sine", "amplitude": 300.0, "frequency": 2.0, "cycles": 20, "offset": 1500.0, "mode": "force"},
        {"type": "ramp", "to": 0.0, "velocity": 0.005},
    ]}  # fmt: skip
    ref = program_from_dict(forced, "<force>").compile(0.0, RATE)
    sine = next(i for i, p in enumerate(ref.pieces) if p.cycles == 20)
    rest = ref.resumed(sine, 7, y=0.0012)
    assert rest.pieces[0].mode == "force" and rest.pieces[0].cycles == 13  # no position ramp toward 1500 "m"
    assert rest.mode_marks()[0] == 0.0 and rest.start_position == 0.0012  # entered in force from 1.2 mm


def _raw() -> dict[str, Any]:
    import tomllib

    return tomllib.loads(FATIGUE)


class _Script:
    """The operator: start, (the fault trips), reset, then resume-test with the interrupted run's record."""

    def __init__(self, tmp: Path, program: ProgramRun) -> None:
        self.tmp, self.program = tmp, program
        self.runs = tmp / "runs"
        self.runs.mkdir()
        self.step = "start"
        self.faulted_at = -1
        self.replies: dict[str, Any] = {}
        self.status: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.first_record: Path | None = None

    def __call__(self, d: Daemon, now_ns: int) -> None:
        n = d.ticker.cycles
        if self.step == "start" and d.op_state() is OpState.READY:
            d.runs = RunRecorder(d.cfg, d.ring, self.runs)
            d.operator.listeners.append(self.events.append)
            self.replies["start"] = operator_says(d, Command.START, self.program)
            self.step = "running"
        elif self.step == "running" and d.op_state() is OpState.RUNNING and n % 500 == 0:
            self.status.append(d.operator.status())
        elif self.step == "running" and d.op_state() is OpState.FAULT:
            self.step, self.faulted_at = "faulted", n
        elif self.step == "faulted" and n == self.faulted_at + 500:  # the sensor is back: reset
            self.replies["reset"] = operator_says(d, Command.RESET)
            self.step = "reset"
        elif self.step == "reset" and d.op_state() is OpState.READY and d.operator.last_status:
            assert d.runs is not None
            d.runs.close()  # the interrupted run's record written (a join, not a sleep)
            [self.first_record] = d.runs.written
            d.runs = RunRecorder(d.cfg, d.ring, self.runs)
            resumer = Resumer(self.runs, _checker)
            rest = resumer(self.first_record.stem, d.driver.measurement.position.y)
            self.replies["resume-test"] = operator_says(d, Command.RESUME_TEST, rest)
            self.step = "resumed"
        elif self.step == "resumed" and d.op_state() is OpState.RUNNING and n % 500 == 0:
            self.status.append(d.operator.status())


def test_a_test_interrupted_by_a_fault_and_resumed_after_reset_ends_with_its_programmed_count(tmp_path: Path) -> None:
    path = tmp_path / "fatigue.toml"
    path.write_text(FATIGUE)
    cfg = sim_config(loop={"duration": 0.0}, reference={"autostart": False})
    script = _Script(tmp_path, _checker(str(path), 0.0))
    fault = FaultSpec("silent", "position", at=6.0, duration=0.2)  # in the 20-cycle sine (1.1 s to 11.1 s)
    sim = run_sim(cfg, faults=(fault,), on_cycle=script, mailbox=Mailbox(), stop_when_done=True)
    assert sim.daemon.runs is not None
    sim.daemon.runs.close()
    assert all(r.reply is not None and r.reply.accepted for r in script.replies.values()), script.replies
    assert "resuming test" in script.replies["resume-test"].reply.reason
    assert script.first_record is not None
    first = json.loads(script.first_record.read_text())
    [second_path] = [p for p in sim.daemon.runs.written]
    second = json.loads(second_path.read_text())

    # the records: one test over two runs, its count where the fault stopped it, then the programmed total
    assert first["outcome"] == "fault" and second["outcome"] == "done", (first["reason"], second["reason"])
    assert first["test"]["id"] == second["test"]["id"] and (first["test"]["run"], second["test"]["run"]) == (1, 2)
    assert second["test"]["resumed_from"] == script.first_record.stem and first["row_schema"] == 2
    k = first["counters"]["total_cycles"]
    assert 5 <= k <= 15 and first["counters"]["segment"] == 2 and first["counters"]["segment_cycles"] == k
    assert second["counters"]["cycles_start"] == k and second["counters"]["total_cycles"] == PROGRAMMED
    assert second["counters"]["per_segment"] == [
        {"segment": 2, "cycles": 20, "programmed": 20}, {"segment": 3, "cycles": 8, "programmed": 8},
    ]  # fmt: skip

    # the rows: the count never goes back, it goes on from k in the second run, and ends at the total
    rows = sim.rows
    counted = rows["cycle_count"][rows["segment"] > 0]
    assert np.all(np.diff(counted.astype(np.int64)) >= 0) or _two_runs_monotone(rows)
    assert int(counted.max()) == PROGRAMMED
    faulted = np.flatnonzero(rows["state"] == 3)
    assert int(rows["cycle_count"][faulted[0] - 1]) == k and int(rows["segment"][faulted[0] - 1]) == 2

    # status and events carry the counters
    totals = [s["program"]["counters"]["total_cycles"] for s in script.status if s["program"]["counters"]]
    assert totals and totals == sorted(totals) and totals[-1] > k
    seg_events = [e for e in script.events if e.get("event") == "program" and "total_cycles" in e]
    assert seg_events and seg_events[-1]["total_cycles"] == PROGRAMMED
    assert any(e.get("segment") == 3 and e.get("block_plays") == 2 for e in seg_events)

    # one report over both runs: the test's total count
    from hild.app.runreport import analyse, load_runs

    report = analyse(load_runs([str(script.first_record), str(second_path)]))
    assert report.test_cycles == PROGRAMMED and report.programmed_cycles == PROGRAMMED
    assert report.test_id == first["test"]["id"]
    from hild.app.reportpage import render

    page = render(report)
    assert f"{PROGRAMMED} of {PROGRAMMED} programmed" in page and f"0 → {k}" in page and f"{k} → {PROGRAMMED}" in page


def _two_runs_monotone(rows: np.ndarray) -> bool:
    """Within each program run (rows between segment 0 and the next), the count never goes back."""
    seg, cnt = rows["segment"].astype(np.int64), rows["cycle_count"].astype(np.int64)
    runs = np.split(cnt, np.flatnonzero(np.diff((seg > 0).astype(int)) != 0) + 1)
    return all(np.all(np.diff(r) >= 0) for r in runs)


def _record(runs: Path, stem: str, **changes: Any) -> Path:
    """A run record as the recorder writes one (files not needed to resume), with ``changes``."""
    doc: dict[str, Any] = {
        "format": "hild-run 1", "rig": "sim", "program": "fatigue", "program_source": "/nonexistent/fatigue.toml",
        "program_sha256": hashlib.sha256(FATIGUE.encode()).hexdigest(), "drive_files": [], "config": "sim.toml",
        "config_sha256": "", "rate_hz": 1000.0, "start_utc": "2026-01-01T00:00:00Z", "end_utc": "2026-01-01T00:01:00Z",
        "start_cycle": 0, "end_cycle": 10, "rows": 11, "controlled_rows": 11, "rows_lost": 0, "outcome": "fault",
        "reason": "x", "files": [f"{stem}.parquet"], "row_schema": 2,
        "test": {"id": "0" * 32, "run": 1, "resumed_from": "", "start_m": 0.0},
        "counters": {"total_cycles": 9, "programmed_cycles": PROGRAMMED, "piece": 1},
    }  # fmt: skip
    for k, v in changes.items():
        if "." in k:
            outer, inner = k.split(".")
            doc[outer] = {**doc[outer], inner: v}
        else:
            doc[k] = v
    p = runs / f"{stem}.json"
    p.write_text(json.dumps(doc))
    return p


#: (stem, changes, what the refusal names)
BAD_RECORDS: list[tuple[str, dict[str, Any], str]] = [
    ("done", {"outcome": "done"}, r"the test is over"),
    ("old", {"test": None, "counters": None}, r"no 'test' and 'counters'"),
    ("half", {"test": None}, r"'test' and 'counters': expected two tables"),
    ("test-list", {"test": [1, 2]}, r"'test' and 'counters': expected two tables"),
    ("bad-id", {"test.id": "../../etc/passwd"}, r"test\.id"),
    ("id-type", {"test.id": 5}, r"test\.id"),
    ("huge-count", {"counters.total_cycles": 10**30}, r"total_cycles"),
    ("neg-count", {"counters.total_cycles": -1}, r"total_cycles"),
    ("str-count", {"counters.total_cycles": "9"}, r"total_cycles"),
    ("bool-count", {"counters.total_cycles": True}, r"total_cycles"),
    ("above", {"counters.total_cycles": PROGRAMMED + 1}, r"above programmed_cycles"),
    ("piece-huge", {"counters.piece": 10**9}, r"piece"),
    ("nested", {"counters": {"total_cycles": [[[[9]]]], "programmed_cycles": 1, "piece": 1}}, r"total_cycles"),
    ("start-str", {"test.start_m": "0"}, r"start_m"),
    ("start-null", {"test.start_m": None}, r"start_m"),
    ("run-huge", {"test.run": 10**12}, r"'run'"),
    ("config-ref", {"program_sha256": ""}, r"config's own reference"),
    ("not-a-record", {"format": "something else"}, r"format"),
    ("changed", {"program_sha256": "ab" * 32}, r"changed since the test ran"),
]


@pytest.mark.parametrize(("stem", "changes", "pattern"), BAD_RECORDS, ids=[b[0] for b in BAD_RECORDS])
def test_a_record_that_cannot_be_resumed_is_refused_naming_what_is_wrong(
    tmp_path: Path, stem: str, changes: dict[str, Any], pattern: str
) -> None:
    prog = tmp_path / "fatigue.toml"
    prog.write_text(FATIGUE)
    _record(tmp_path, stem, program_source=str(prog), **changes)
    with pytest.raises(RunRecordError, match=pattern):
        Resumer(tmp_path, _checker)(stem, 0.0)


def test_a_resumable_record_gives_the_rest_of_its_test_and_junk_around_it_is_refused(tmp_path: Path) -> None:
    prog = tmp_path / "fatigue.toml"
    prog.write_text(FATIGUE)
    _record(tmp_path, "good", program_source=str(prog))
    resume = Resumer(tmp_path, _checker)
    rest = resume("good", 0.001)
    assert rest.test is not None and rest.test.run == 2 and rest.test.resumed_from == "good"
    assert rest.reference.counts.before[0] == 9 and rest.checked_from == 0.001
    with pytest.raises(RunRecordError, match="position is not known"):
        resume("good", math.nan)
    with pytest.raises(RunRecordError, match="no such run record"):
        resume("nonesuch", 0.0)
    (tmp_path / "link.json").symlink_to(tmp_path / "good.json")
    with pytest.raises(RunRecordError, match="symbolic link"):
        resume("link", 0.0)
    (tmp_path / "garbage.json").write_bytes(b"\xff\x00" * 100)
    with pytest.raises(RunRecordError, match="not UTF-8|not a run record"):
        resume("garbage", 0.0)


def test_a_run_the_test_already_went_on_from_is_not_resumed_again(tmp_path: Path) -> None:
    """Only the test's last run is resumed: an earlier one would run again the cycles a later run has done (the
    specimen's count above the test's), and a test a later run finished would start over."""
    prog = tmp_path / "fatigue.toml"
    prog.write_text(FATIGUE)
    first, second = "sim-fatigue-20260101T000000Z", "sim-fatigue-20260101T000200Z"
    _record(tmp_path, first, program_source=str(prog))
    _record(tmp_path, second, program_source=str(prog), start_utc="2026-01-01T00:02:00Z",
            **{"test.run": 2, "test.resumed_from": first, "counters.total_cycles": 15})  # fmt: skip
    _record(tmp_path, "sim-fatigue-20260101T000300Z", program_source=str(prog),
            **{"test.id": "1" * 32, "test.run": 7})  # another test's run beside: not this one's  # fmt: skip
    (tmp_path / "sim-fatigue-20260101T000400Z.json").write_bytes(b"\xff")  # an unreadable one: not this test's
    resume = Resumer(tmp_path, _checker)
    with pytest.raises(RunRecordError, match=f"{first}.json: the test went on in its run 2, {second}: resume-test"):
        resume(first, 0.0)
    rest = resume(second, 0.0)  # its last run
    assert rest.test is not None and rest.test.run == 3 and rest.reference.counts.before[0] == 15


def test_a_run_of_another_rig_is_not_resumed_on_this_one(tmp_path: Path) -> None:
    """Rigs may share a runs directory (the shipped rig config's): another rig's test is its specimen's count."""
    prog = tmp_path / "fatigue.toml"
    prog.write_text(FATIGUE)
    _record(tmp_path, "rig2-fatigue-20260101T000000Z", program_source=str(prog), rig="rig2")
    with pytest.raises(RunRecordError, match="a run of rig 'rig2', not of this daemon's rig 'sim'"):
        Resumer(tmp_path, _checker, rig="sim")("rig2-fatigue-20260101T000000Z", 0.0)
    rest = Resumer(tmp_path, _checker, rig="rig2")("rig2-fatigue-20260101T000000Z", 0.0)
    assert rest.test is not None and rest.test.run == 2


def test_the_rest_of_a_test_is_checked_against_the_limits_not_only_the_whole_program(tmp_path: Path) -> None:
    """A cyclic piece resumed with fewer cycles left than its fades took is faded in and out over a quarter of what
    is left (ProgramReference.resumed), more steeply than the piece that was checked: a 2 Hz sine whose fades took a
    period each, resumed for its last cycle, fades over an eighth of a period and asks the nominal model for about
    three times the load pressure it was checked for (more than the supply gives). Only the whole program was
    checked before; the rest is checked too, and refused."""
    from hild.app.programs import RigPrograms, close_worker
    from hild.errors import ProgramLimitError

    prog = tmp_path / "steep.toml"
    prog.write_text(
        '[program]\nname = "steep"\n[[segments]]\ntype = "sine"\namplitude = 0.025\nfrequency = 2.0\ncycles = 20\n'
        "offset = 0.0\n"
    )
    sha = hashlib.sha256(prog.read_bytes()).hexdigest()
    checker = RigPrograms(sim_config(rig={"programs_dir": str(tmp_path)}))
    try:
        assert checker(str(prog), 0.0).reference.counts.total == 20  # the whole program fits
        resume = Resumer(tmp_path, checker)
        _record(tmp_path, "early", program="steep", program_source=str(prog), program_sha256=sha,
                counters={"total_cycles": 10, "programmed_cycles": 20, "piece": 0})  # fmt: skip
        assert resume("early", 0.0).reference.counts.before[0] == 10  # half the cycles left: the same fades
        _record(tmp_path, "late", program="steep", program_source=str(prog), program_sha256=sha,
                counters={"total_cycles": 19, "programmed_cycles": 20, "piece": 0})  # fmt: skip
        with pytest.raises(ProgramLimitError, match=r"load pressure [\d.]+ MPa .* exceeds"):
            resume("late", 0.0)
    finally:
        close_worker()  # the checking worker this test started


def test_hild_ctl_status_shows_the_test_s_counters() -> None:
    from hild.cli.ctl import format_status

    counters = {"total_cycles": 12, "programmed_cycles": 28, "segment": 2, "segment_cycles": 12,
                "segment_programmed": 20, "block_play": 0, "test_id": "ab" * 16, "run": 2}  # fmt: skip
    text = format_status({"state": "RUNNING", "status": {"rig": "r", "program": {"counters": counters}}})
    assert "cycles    12 of 28 (test abababab, run 2); segment 2: 12 of 20" in text
    assert "  cycles " not in format_status({"state": "READY", "status": {"program": {"counters": {}}}})


@pytest.mark.parametrize("bad", ["../../etc/passwd", "/var/lib/hild/runs/x.json", "x" * 201, "a b"])
def test_hild_ctl_resume_test_with_a_path_or_junk_is_a_bad_argument(bad: str) -> None:
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "hild", "ctl", "--socket", "/nonexistent/hild.sock", "resume-test", bad],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "not a path" in done.stderr, done.stderr


def _sines(spec: list[tuple[int, float]], block: int) -> dict[str, Any]:
    """A program of sine segments (cycles, frequency), the last ``block`` of them in a repeat block of 2."""
    segs = [{"type": "sine", "amplitude": 0.001, "frequency": f, "cycles": n} for n, f in spec]
    top, inner = segs[: len(segs) - block], segs[len(segs) - block :]
    body = top + ([{"type": "repeat", "count": 2, "segments": inner}] if inner else [])
    return {"program": {"name": "p", "home": 0.0}, "segments": [{"type": "hold", "seconds": 0.05}, *body]}


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(
    spec=st.lists(st.tuples(st.integers(1, 6), st.sampled_from([2.0, 5.0, 10.0])), min_size=1, max_size=4),
    block=st.integers(0, 2),
    cut=st.floats(0.0, 1.0),
)
def test_the_count_rises_to_the_programmed_total_and_a_resume_anywhere_ends_there_too(
    spec: list[tuple[int, float]], block: int, cut: float
) -> None:
    ref = program_from_dict(_sines(spec, min(block, len(spec))), "<p>").compile(0.0, RATE)
    total = sum(n for n, _ in spec) + sum(n for n, _ in spec[len(spec) - min(block, len(spec)) :])
    assert ref.counts.total == total
    ts = np.linspace(0.0, ref.duration, 200)
    counts = [ref.count_at(float(t))["total_cycles"] for t in ts]
    assert counts == sorted(counts) and counts[-1] == total
    at = ref.count_at(cut * ref.duration)  # interrupted there: the rest, and the rest of the rest, end at the total
    rest = ref.resumed(at["piece"], at["total_cycles"], 0.0005)
    assert rest.count_at(0.0)["total_cycles"] == at["total_cycles"]
    assert rest.count_at(rest.duration)["total_cycles"] == total
    end = ref.count_at(ref.duration)  # interrupted after its last cycle: only the way to its end is left
    assert ref.resumed(end["piece"], end["total_cycles"], 0.0).count_at(0.0)["total_cycles"] == total
    again = rest.count_at(0.5 * rest.duration)
    rest2 = ref.resumed(again["piece"], again["total_cycles"], 0.0)
    assert rest2.count_at(rest2.duration)["total_cycles"] == total
    assert max(max(step) for *_, step in rest.boundary_steps()) < 1e-9 if len(rest.pieces) > 1 else True


def test_the_loop_s_count_holds_through_a_hold_and_resume_and_freezes_at_a_stop() -> None:
    """Motion.follow's per-cycle count, cycle by cycle, against the reference's own count at the same time."""
    from hild.daemon.motion import REARM_CYCLES
    from tests.test_motion import PERIOD_NS, _motion

    motion, _, _ = _motion()
    ref = program_from_dict(_raw(), "<fatigue>").compile(0.0, RATE)
    motion.start(ProgramRun("fatigue", ref, source="file"))
    n = 0

    def cycles(k: int) -> list[int]:
        nonlocal n
        got = []
        for _ in range(k):
            motion.follow(n, n * PERIOD_NS, 0.0, 0.0, 0)
            n += 1
            got.append(motion.cycle_count)
        return got

    cycles(REARM_CYCLES)
    run = cycles(4000)  # 4 s: the ramp (~1 s), then some 6 periods of the 2 Hz sine
    t = motion.t_ref((n - 1) * PERIOD_NS)
    assert run == sorted(run) and run[-1] == ref.count_at(t)["total_cycles"] >= 5 and motion.segment == 2
    assert motion.hold(None, motion.t_next(n * PERIOD_NS)) == "held"
    now = motion.counters()  # the status between the command and the next cycle: where the count is
    assert (now["total_cycles"], now["segment"], now["segment_cycles"]) == (run[-1], 2, run[-1])
    held = cycles(3000)
    assert held[0] == run[-1] and held == sorted(held) and held[-1] - held[0] <= 1  # the brake ends the cycle at most
    assert motion.resume(None, motion.t_next(n * PERIOD_NS)) == "resumed"
    resumed = cycles(3000)
    assert resumed[0] == held[-1] and resumed[-1] > held[-1]
    assert motion.stop(None, motion.t_next(n * PERIOD_NS)).startswith("stopping")
    stopping = cycles(500)
    assert set(stopping) == {resumed[-1]}  # a stop freezes the count: the cycle it cuts short is not done
    assert motion.counters()["total_cycles"] == resumed[-1] and motion.counters()["segment"] == 2
    motion.dropped()  # out of ACTIVE: the row's counters are zero, the run's are kept for its record
    assert (motion.segment, motion.cycle_count) == (0, 0) and motion.counters()["total_cycles"] == resumed[-1]


def test_the_row_carries_the_load_cell_s_force() -> None:
    """With a specimen in the emulated rig its load cell sends SENSOR_FORCE: the row's force is what was read."""
    from hild.model.scenario import load_scenario

    cfg = sim_config(loop={"duration": 0.3})
    sim = run_sim(cfg, scenario=load_scenario("specimen"))
    force = sim.rows["force"].astype(float)
    assert np.isfinite(force[-200:]).all() and np.ptp(force[-200:]) > 0.0  # read every cycle, not a constant
    assert force[-1] == np.float32(sim.daemon.driver.measurement.force.f)
