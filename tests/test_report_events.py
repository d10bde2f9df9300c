"""`hild report RUN` with the run's events table (``<stem>.events.parquet``) and its acquisition's peak/valley table
(``<stem>.peaks.parquet``): the page lists each program event and detector trip (time, test cycle, segment, name,
condition, action, reason) and marks the program's on the plots, and shows each cycle's peak and valley against its
segment's targets; over a resumed test too; every hostile table refused in one line, exit 2, nothing written; and,
rendered by headless Chromium, the event marks and the events' rows are seen in the screenshot."""

from __future__ import annotations

import html
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hild.app.runreport import MAX_EVENTS, analyse, load_runs
from tests.report_support import CHROMIUM, report_once, screenshot, write_run
from tests.report_support import report_cli as _report

pytest.importorskip("pyarrow")
pytest.importorskip("matplotlib")

A = 0.0005  # m: the sine's amplitude of the recorded program run (tests.test_run_events)
OLIVE = (188, 189, 34)  # matplotlib's tab:olive, a program event's line and its row's mark


def _cells(row: str) -> list[str]:
    return [html.unescape(c) for c in re.findall(r"<td[^>]*>(.*?)</td>", row)]


def _section(page: str, start: str, end: str) -> str:
    i = page.index(start)
    return page[i : page.index(end, i)]


def _event_rows(page: str) -> list[tuple[str, list[str]]]:
    """The rows of the page's events table: (the row's class, its cells)."""
    part = _section(page, "<h2>Program events and marks</h2>", "<h2>Events</h2>")
    return [(cls, _cells(row)) for cls, row in re.findall(r"<tr class='(ev-\w+)'>(.*?)</tr>", part)]


def _peak_rows(page: str) -> list[list[str]]:
    part = _section(page, "<h3>The run's peak/valley table (acquisition)</h3>", "<h3>Reference against feedback</h3>")
    return [_cells(row) for row in re.findall(r"<tr>(<td.*?)</tr>", part)]


def _read(path: Path) -> dict[str, list[Any]]:
    import pyarrow.parquet as pq

    table = pq.read_table(str(path))
    return {k: table.column(k).to_pylist() for k in table.column_names}


# -- a real run: events and peaks in the page --------------------------------------------------------------------


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A program run of the daemon on the simulated clock (a 0.5 mm 10 Hz sine of 30 cycles), a mark at 10
    cycles, an end at 25, its peak/valley table acquired; the record's stem."""
    from tests.test_run_events import _program, _record, _station_scenario

    events = [{"cycles": 10, "action": "mark", "name": "ten"}, {"cycles": 25, "action": "end", "name": "over"}]
    _, stem, _ = _record(tmp_path_factory.mktemp("run"), _program(events, {"peak_valley": True}),
                         scenario=_station_scenario())  # fmt: skip
    return stem


@pytest.fixture(scope="module")
def recorded_page(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``hild report`` of :func:`recorded`, rendered once for the tests that only read the page (its text, its
    screenshot); the page's path."""
    out = tmp_path_factory.mktemp("page") / "r.html"
    code, err = report_once(str(recorded), "--out", str(out))
    assert code == 0, err
    return out


def test_the_report_lists_each_program_event_as_the_archive_has_it_and_marks_it(
    recorded: Path, recorded_page: Path
) -> None:
    page = recorded_page.read_text()
    archived = _read(recorded.with_name(recorded.name + ".events.parquet"))
    t0 = _read(recorded.with_name(recorded.name + ".parquet"))["t_s"][0]  # the test's time axis starts there
    rows = _event_rows(page)
    assert [cls for cls, _ in rows] == ["ev-program", "ev-program"]
    assert len(archived["name"]) == 2
    for (_, cells), k in zip(rows, range(2), strict=True):
        t, cycle, segment, measured, run, source, name, condition, action, reason = cells
        assert float(t) == pytest.approx(archived["t"][k] - t0, abs=1e-3)
        assert int(cycle) == archived["cycle"][k] and int(segment) == archived["segment"][k] == 2
        assert int(measured) == archived["segment_cycle"][k] and run == recorded.name and source == "program"
        assert (name, condition, action, reason) == (
            archived["name"][k], archived["condition"][k], archived["action"][k], archived["reason"][k]
        )
    assert [c[6:9] for _, c in rows] == [["ten", "cycles", "mark"], ["over", "cycles", "end"]]
    assert int(rows[1][1][1]) - int(rows[0][1][1]) == 15  # the test's count: 10 cycles, then 25
    assert "Olive lines: a program event (its mark, hold, stop, end or jump)." in page
    # self-contained: no address of anything but the page's own images
    assert not re.search(r"(src|href)=['\"](?!data:)", page) and "http://" not in page.replace(
        "http-equiv", ""
    ) and "https://" not in page


def test_the_report_shows_each_cycle_s_peak_and_valley_against_its_segment_s_targets(
    recorded: Path, recorded_page: Path
) -> None:
    page = recorded_page.read_text()
    peaks = _read(recorded.with_name(recorded.name + ".peaks.parquet"))
    rows = _peak_rows(page)
    assert len(rows) == len(peaks["cycle"]) >= 20
    for k, cells in enumerate(rows):
        cycle, segment, t_peak, peak, peak_err, t_valley, valley, valley_err = cells
        assert int(cycle) == peaks["cycle"][k] and int(segment) == peaks["segment"][k] == 2
        assert float(t_peak) == pytest.approx(A * 1e3) and float(t_valley) == pytest.approx(-A * 1e3)  # +-0.5 mm
        assert float(peak) == pytest.approx(peaks["peak"][k] * 1e3, abs=1e-4)
        assert float(valley) == pytest.approx(peaks["valley"][k] * 1e3, abs=1e-4)
        assert float(peak_err) == pytest.approx((peaks["peak"][k] - A) / A * 100.0, abs=2e-3)
        assert float(valley_err) == pytest.approx((peaks["valley"][k] + A) / A * 100.0, abs=2e-3)
    assert "target peak [mm]" in page and "valley err [%]" in page


# -- a resumed test of two runs (synthetic records) --------------------------------------------------------------


def _with_tables(
    json_path: Path,
    events: list[tuple[Any, ...]] | None,
    peaks: dict[str, Any] | None = None,
    doc: dict[str, Any] | None = None,
) -> Path:
    """Add an events table (rows as :data:`hild.app.runrecord.EVENT_COLUMNS`) and a peak/valley table to a
    record :func:`write_run` wrote, listed in its JSON as the recorder lists them."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hild.app.runrecord import events_table

    rec = json.loads(json_path.read_text())
    stem = json_path.name[: -len(".json")]
    if events is not None:
        pq.write_table(events_table(events), str(json_path.with_name(f"{stem}.events.parquet")))
        rec["files"].append(f"{stem}.events.parquet")
        rec["events"] = {"rows": len(events), "dropped": 0}
    if peaks is not None:
        pq.write_table(pa.table(peaks), str(json_path.with_name(f"{stem}.peaks.parquet")))
        rec["files"].append(f"{stem}.peaks.parquet")
        rows = len(next(iter(peaks.values())))
        rec["acquisition"] = {"settings": {"peak_valley": True}, "rows": {"peaks": rows}}
    rec.update(doc or {})
    json_path.write_text(json.dumps(rec))
    return json_path


def _peaks(cycles: range, peak: float = 0.0036, target: float | None = 0.004) -> dict[str, Any]:
    n = len(cycles)
    out: dict[str, Any] = {
        "cycle": np.asarray(list(cycles), dtype=np.uint64), "segment": np.full(n, 2, dtype=np.uint16),
        "peak": np.full(n, peak), "t_peak": np.arange(n) * 0.2, "valley": np.full(n, -peak),
        "t_valley": np.arange(n) * 0.2 + 0.1,
    }  # fmt: skip
    if target is not None:
        out["target_peak"], out["target_valley"] = np.full(n, target), np.full(n, -target)
    return out


def _two_runs(tmp_path: Path) -> tuple[Path, Path]:
    a = write_run(tmp_path, "sim-t-20260101T000000Z", n=2000, faults=((1500, 5),), program="t")
    b = write_run(tmp_path, "sim-t-20260101T001000Z", n=2000, t0=3.0, program="t", start_utc="2026-01-01T00:10:00Z")
    _with_tables(a, [
        (0.5, 600, 3, 2, 3, "program", "three", "cycles", "mark", "event 'three': 3 cycles played (event at 3)"),
        (1.2, 1300, 6, 2, 0, "detector", "near-peak", "tripped", "indicate", "detector near-peak tripped"),
    ], _peaks(range(1, 8)))  # fmt: skip
    _with_tables(b, [
        (3.7, 2800, 14, 2, 4, "program", "", "peak_drift", "stop", "event peak_drift (stop): peak +3.9 mm drifted"),
    ], _peaks(range(8, 18), peak=0.0039, target=None))  # fmt: skip
    return a, b


def test_a_resumed_test_lists_the_events_of_its_runs_in_order_on_one_time_axis_with_their_peaks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = _two_runs(tmp_path)
    rep = analyse(load_runs([str(a), str(b)]))
    assert [(e.run, e.source, e.cycle) for e in rep.program_events] == [(0, "program", 3), (0, "detector", 6),
                                                                        (1, "program", 14)]  # fmt: skip
    assert [e.t for e in rep.program_events] == pytest.approx([0.5, 1.2, 2.0 + 0.7])  # b's t0 3.0 at 2.0 s
    assert rep.acquired is not None and rep.acquired.n == 17
    assert np.isnan(rep.acquired.target_peak[7:]).all()  # b's table of before the targets: none, not made up
    out = tmp_path / "t.html"
    assert _report(capsys, str(a), str(b), "--out", str(out))[0] == 0
    page = out.read_text()
    rows = _event_rows(page)
    assert [(cls, c[1], c[2], c[4], c[6], c[8]) for cls, c in rows] == [
        ("ev-program", "3", "2", a.name[:-5], "three", "mark"),
        ("ev-detector", "6", "2", a.name[:-5], "near-peak", "indicate"),
        ("ev-program", "14", "2", b.name[:-5], "–", "stop"),
    ]
    assert [float(c[0]) for _, c in rows] == pytest.approx([0.5, 1.2, 2.7])
    assert rows[1][1][3] == "–" and rows[1][1][7] == "tripped"  # a detector counts no segment cycles
    peaks = _peak_rows(page)
    assert [int(c[0]) for c in peaks] == list(range(1, 18))
    assert peaks[0][2:5] == ["4.0000", "3.6000", "-10.000"] and peaks[-1][2:5] == ["–", "3.9000", "–"]


def test_a_record_without_an_events_table_says_so_and_one_with_an_empty_one_says_none_fired(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old = write_run(tmp_path / "old", "sim-o-20260101T000000Z")
    quiet = _with_tables(write_run(tmp_path / "new", "sim-q-20260101T000000Z"), [])
    pages = []
    for run in (old, quiet):
        out = run.with_suffix(".html")
        assert _report(capsys, str(run), "--out", str(out))[0] == 0
        pages.append(out.read_text())
    assert "No events table recorded with the run" in pages[0] and "peak/valley table (acquisition)" not in pages[0]
    assert "No program event fired and no detector tripped in the run." in pages[1]
    assert "Olive lines" not in pages[0] + pages[1]


def test_more_events_than_the_bound_are_counted_not_listed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    n = MAX_EVENTS + 700
    many = [(i * 1e-3, 100 + i, i, 2, i, "program", "m", "cycles", "mark", "a mark") for i in range(n)]
    run = _with_tables(write_run(tmp_path, "sim-m-20260101T000000Z"), many, doc={"events": {"rows": n, "dropped": 9}})
    rep = analyse(load_runs([str(run)]))
    assert len(rep.program_events) == MAX_EVENTS and rep.program_events_dropped == 700 + 9
    out = tmp_path / "m.html"
    assert _report(capsys, str(run), "--out", str(out))[0] == 0
    page = out.read_text()
    assert len(_event_rows(page)) == MAX_EVENTS and f"{700 + 9} more events not listed." in page


# -- hostile tables ----------------------------------------------------------------------------------------------

_EV = (0.5, 600, 3, 2, 3, "program", "three", "cycles", "mark", "a reason")


def _events_file(tmp_path: Path, columns: dict[str, Any]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp_path / "sim-h-20260101T000000Z.events.parquet"
    pq.write_table(pa.table(columns), str(path))


def _good_columns() -> dict[str, Any]:
    from hild.app.runrecord import EVENT_COLUMNS

    return {k: [v] for k, v in zip(EVENT_COLUMNS, _EV, strict=True)}


def _replace(**kw: Any) -> Any:
    """The events table of one good row with columns replaced (None: left out; (type, values): of that type)."""

    def edit(tmp_path: Path) -> None:
        import pyarrow as pa

        cols = _good_columns()
        for k, v in kw.items():
            if v is None:
                del cols[k]
            elif isinstance(v, tuple):
                cols[k] = pa.array(v[1], type=getattr(pa, v[0])())
            else:
                cols[k] = v
        _events_file(tmp_path, cols)

    return edit


def _json(**kw: Any) -> Any:
    def edit(tmp_path: Path) -> None:
        path = tmp_path / "sim-h-20260101T000000Z.json"
        doc = json.loads(path.read_text())
        doc.update(kw)
        path.write_text(json.dumps(doc))

    return edit


def _peaks_file(cycles: range = range(1, 4), **kw: Any) -> Any:
    def edit(tmp_path: Path) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = _peaks(cycles)
        cols.update(kw)
        pq.write_table(pa.table(cols), str(tmp_path / "sim-h-20260101T000000Z.peaks.parquet"))

    return edit


def _garbage(name: str, data: bytes) -> Any:
    def edit(tmp_path: Path) -> None:
        (tmp_path / f"sim-h-20260101T000000Z.{name}.parquet").write_bytes(data)

    return edit


def _symlink(tmp_path: Path) -> None:
    path = tmp_path / "sim-h-20260101T000000Z.events.parquet"
    target = tmp_path / "elsewhere.parquet"
    path.rename(target)
    path.symlink_to(target)


HOSTILE: list[tuple[Any, str]] = [
    (_replace(t=[math.nan]), r"events\.parquet: column t, row 0: not a finite value in range"),
    (_replace(t=[math.inf]), r"events\.parquet: column t, row 0: not a finite value in range"),
    (_replace(t=[1e300]), r"events\.parquet: column t, row 0: not a finite value in range"),
    (_replace(cycle=[-1]), r"events\.parquet: column cycle, row 0: not a finite value in range"),
    (_replace(segment=[2**70 * 1.0]), r"column segment, row 0: not a finite value in range"),
    (_replace(segment_cycle=("int64", [None])), r"column segment_cycle, row 0: not a finite value in range"),
    (_replace(name=[5]), r"events\.parquet: column name is int64, expected text"),
    (_replace(t=["0.5"]), r"events\.parquet: column t is string, expected numbers"),
    (_replace(reason=None), r"events\.parquet: no column reason"),
    (_replace(name=["a\x00b"]), r"column name, row 0: a string of at most 4096 characters without NUL expected"),
    (_replace(reason=["r" * 100_000]), r"column reason, row 0: a string of at most 4096 characters"),
    (_replace(action=("string", [None])), r"column action, row 0: a string of at most"),
    (_replace(name=("null", [None])), r"events\.parquet: column name is null, expected text"),
    (_replace(**{k: v * 2 for k, v in _good_columns().items()}),
     r"events\.parquet: 2 rows, but the run's JSON says 1: a truncated or replaced file"),
    (_garbage("events", b"PAR1" + b"\x00" * 64), r"events\.parquet: the run's events table is not a readable Parquet"),
    (_garbage("events", b""), r"the run's events table is not a readable Parquet file"),
    (lambda p: (p / "sim-h-20260101T000000Z.events.parquet").unlink(), r"the run's events table is missing"),
    (_symlink, r"events\.parquet: the run's events table is a symbolic link: refused"),
    (_json(events="x"), r"key 'events': expected a table of rows and dropped"),
    (_json(events=[1, 2]), r"key 'events': expected a table of rows and dropped"),
    (_json(events={"rows": -1, "dropped": 0}), r"events: key 'rows' = -1: outside \[0, 2\*\*63 - 1\]"),
    (_json(events={"rows": True, "dropped": 0}), r"events: key 'rows': expected an integer, got bool"),
    (_json(events={"rows": 1, "dropped": 1.5}), r"events: key 'dropped': expected an integer, got float"),
    (_json(events={"rows": 1, "dropped": 10**30}), r"events: key 'dropped' = 1000000000000000000000000000000: outside"),
    (_json(events={"rows": 1}), r"events: key 'dropped': expected an integer, got NoneType"),
    (_peaks_file(peak=np.array([0.001, math.inf, 0.001])), r"peaks\.parquet: column peak, row 1: inf is not a finite"),
    (_peaks_file(valley=np.array([math.nan] * 3)), r"peaks\.parquet: column valley, row 0: nan is not a finite"),
    (_peaks_file(target_peak=np.array([1e300] * 3)), r"column target_peak, row 0: 1e\+300 is not a finite value"),
    (_peaks_file(target_valley=np.array(["a", "b", "c"])), r"column target_valley is string, expected numbers"),
    (_peaks_file(cycle=np.array([1, -2, 3])), r"column cycle, row 1: -2.0 is not a finite value"),
    (_peaks_file(segment=np.array([1.5e19] * 3)), r"column segment, row 0: 1.5e\+19 is not a finite value"),
    (_peaks_file(range(1, 5)), r"peaks\.parquet: 4 rows, but the run's JSON says 3"),
    (_garbage("peaks", b"\xff" * 1000), r"peaks\.parquet: the run's peak/valley table is not a readable Parquet"),
    (_json(acquisition={"rows": {"peaks": 10**7}}), r"key 'acquisition\.rows\.peaks' = 10000000: above the bound"),
    (_json(acquisition={"rows": {"peaks": "3"}}), r"acquisition\.rows: key 'peaks': expected an integer, got str"),
    (_json(acquisition={"rows": []}), r"key 'acquisition\.rows': expected a table \(the peaks file is listed\)"),
    (_json(acquisition="x"), r"key 'acquisition\.rows': expected a table"),
    (_json(files=["sim-h-20260101T000000Z.parquet", "sim-h-20260101T000000Z.events.parquet/../x.events.parquet"]),
     r"files\[1\] = .*not a file of this run"),
    (_json(files=["sim-h-20260101T000000Z.parquet", "sim-h-20260101T000000Z.event.parquet"]),
     r"not a kind of file a run has: refused"),
]


@pytest.mark.parametrize(("edit", "says"), HOSTILE, ids=[str(i) for i in range(len(HOSTILE))])
def test_a_hostile_events_or_peaks_table_is_refused_in_one_line_exit_2_nothing_written(
    edit: Any, says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _with_tables(write_run(tmp_path, "sim-h-20260101T000000Z"), [_EV], _peaks(range(1, 4)))
    assert analyse(load_runs([str(run)])).program_events  # as written, the record is a good one
    edit(tmp_path)
    out = tmp_path / "r.html"
    code, err = _report(capsys, str(run), "--out", str(out))
    assert code == 2 and re.search(says, err), err
    assert len(err.strip().splitlines()) == 1 and len(err) < 1000
    assert not out.exists() and not list(tmp_path.glob(".r.html.*"))


# -- rendered by Chromium ----------------------------------------------------------------------------------------

WIDTH, HEIGHT = 1280, 9000


def _ink(img: np.ndarray, color: tuple[int, int, int], tol: int = 30) -> np.ndarray:
    """A mask of the pixels of ``img`` (H x W x 3) within ``tol`` of ``color``."""
    return np.all(np.abs(img.astype(int) - np.array(color)) <= tol, axis=2)


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian: apt-get install chromium)")
def test_chromium_shows_the_event_lines_on_the_plots_and_the_events_rows(recorded_page: Path, tmp_path: Path) -> None:
    """The screenshot of the whole page: olive vertical lines in the plots (one per program event, in the time
    plots and in the peak/valley plots) and an olive mark at the left edge of each event's row."""
    img = screenshot(tmp_path, recorded_page, WIDTH, HEIGHT, "--hide-scrollbars")
    assert img.shape == (HEIGHT, WIDTH, 3)
    olive = _ink(img, OLIVE)
    # the plots: columns holding a tall run of olive pixels are the events' vertical lines, right of the margin
    plots = olive[:, 120:]
    cols = np.flatnonzero(plots.sum(axis=0) > 300)
    assert cols.size, "no olive event line in the screenshot"
    groups = np.split(cols, np.flatnonzero(np.diff(cols) > 3) + 1)
    assert len(groups) >= 2, f"expected a line per event, got olive columns {cols.tolist()}"
    # the events' rows: an olive mark down the table's left edge (inside the page's margin, left of any plot's
    # axes), one row after the other: the grey borders between the rows cross it, one fewer than the rows
    edge = olive[:, 20:60]
    marked = np.flatnonzero(edge.sum(axis=1) >= 4)
    assert marked.size >= 2 * 20, "no olive row marks in the screenshot"
    top, bottom = int(marked[0]), int(marked[-1])
    assert bottom - top + 1 == marked.size  # one mark, the rows' together
    x0 = 20 + int(np.flatnonzero(edge[top:bottom + 1].any(axis=0))[-1]) + 2  # right of the mark
    grey = _ink(img[top : bottom + 1, x0 : x0 + 60], (187, 187, 187), tol=25).all(axis=1)
    borders = np.flatnonzero(grey)
    lines = np.split(borders, np.flatnonzero(np.diff(borders) > 1) + 1)
    inner = [b for b in lines if b.size and 2 < b[0] < bottom - top - 2]
    assert len(inner) == 2 - 1, (top, bottom, borders.tolist())  # two events: one border between their rows
    # the rows' text is drawn beside the mark (dark ink to its right)
    assert _ink(img[top : bottom + 1, x0 : x0 + 800], (17, 17, 17), tol=90).sum() > 200


# -- a real test, interrupted by a fault and resumed: one report over both runs --------------------------------

EVENTS_FATIGUE_EXTRA = """
[acquisition]
peak_valley = true
"""


def test_a_real_test_resumed_after_a_fault_is_one_report_with_the_events_and_peaks_of_both_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The counters' fatigue test (tests.test_counters) with a mark at 3 cycles of its 20-cycle sine and one at
    2 cycles of its repeat block's sine, its peak/valley table acquired; the position sensor silenced at 6 s trips
    it, a reset and ``resume-test`` play the rest: the report over both runs lists each run's events as its events
    table has them, on the test's count, and the peaks of both against their targets."""
    from hild.daemon.operation import ProgramRun
    from hild.model.program import load_program
    from hild.model.scenario import FaultSpec
    from tests import test_counters as tc
    from tests.daemon_support import run_sim, sim_config

    text = tc.FATIGUE.replace(
        "frequency = 2.0\ncycles = 20\n",
        'frequency = 2.0\ncycles = 20\n  [[segments.events]]\n  cycles = 3\n  action = "mark"\n  name = "three"\n',
    ).replace(
        "  frequency = 4.0\n  cycles = 4\n",
        '  frequency = 4.0\n  cycles = 4\n    [[segments.segments.events]]\n    cycles = 2\n    action = "mark"\n'
        '    name = "block two"\n',
    ) + EVENTS_FATIGUE_EXTRA
    assert text.count("[[segments") > tc.FATIGUE.count("[[segments")
    path = tmp_path / "fatigue.toml"
    path.write_text(text)

    def checker(name: str, start: float, resume: Any = None) -> ProgramRun:
        prog = load_program(name)
        ref = prog.compile(start, tc.RATE)
        return ProgramRun(prog.name, ref, source=name, file=Path(name).read_bytes(), acquisition=prog.acquisition)

    monkeypatch.setattr(tc, "_checker", checker)  # the script's resumer compiles the rest with it too
    script = tc._Script(tmp_path, checker(str(path), 0.0))
    fault = FaultSpec("silent", "position", at=6.0, duration=0.2)
    # spy=False: no copy kept of each valve command frame, none is looked at here (the run's records are)
    sim = run_sim(sim_config(loop={"duration": 0.0}, reference={"autostart": False}), faults=(fault,),
                  on_cycle=script, mailbox=tc.Mailbox(), stop_when_done=True, spy=False)  # fmt: skip
    assert sim.daemon.runs is not None
    sim.daemon.runs.close()
    assert script.first_record is not None
    [second] = sim.daemon.runs.written
    first = script.first_record
    docs = [json.loads(p.read_text()) for p in (first, second)]
    assert [d["outcome"] for d in docs] == ["fault", "done"] and docs[0]["test"]["id"] == docs[1]["test"]["id"]
    archived = [_read(p.with_name(p.name[: -len(".json")] + ".events.parquet")) for p in (first, second)]
    assert "three" in archived[0]["name"] and "block two" in archived[1]["name"]

    out = tmp_path / "t.html"
    code, err = _report(capsys, str(first), str(second), "--out", str(out))
    assert code == 0, err
    page = out.read_text()
    rows = _event_rows(page)
    expected = [
        (str(c), str(s), p.name[: -len(".json")], n or "–", a)
        for p, ev in zip((first, second), archived, strict=True)
        for c, s, n, a, src in zip(ev["cycle"], ev["segment"], ev["name"], ev["action"], ev["source"], strict=True)
        if src in ("program", "detector")
    ]
    assert [(c[1], c[2], c[4], c[6], c[8]) for _, c in rows] == expected
    times = [float(c[0]) for _, c in rows]
    assert times == sorted(times)  # one time axis over both runs
    cycles = [int(c[1]) for _, c in rows]
    assert cycles == sorted(cycles) and cycles[-1] > docs[0]["counters"]["total_cycles"]  # after the resume
    three = next(c for _, c in rows if c[6] == "three")
    assert int(three[1]) == 3 and three[2] == "2"
    # the peaks of both runs, on the test's count, against the sines' targets (4 mm and 0; 3 mm and 1 mm)
    peaks = _peak_rows(page)
    counts = [int(c[0]) for c in peaks]
    assert counts == sorted(counts) and counts[-1] >= tc.PROGRAMMED - 1
    assert {(c[1], c[2], c[5]) for c in peaks} <= {("2", "4.0000", "0.0000"), ("3", "3.0000", "1.0000")}
    assert {c[1] for c in peaks} == {"2", "3"}
    assert "Grey dashed lines: the boundaries between runs." in page
