"""`hild report RUN`: the report of a recorded run shows its outcome, error, signals, cycles, events, program and
digests; a long run is streamed in bounded memory; every hostile run record is refused in one line, exit 2,
nothing written; and the page, rendered by headless Chromium, shows its plots (the screenshot is looked at)."""

from __future__ import annotations

import html
import json
import math
import os
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.app.runreport import BUCKETS, Turning, analyse, load_runs
from tests.report_support import CHROMIUM, program_run, screenshot, write_run
from tests.report_support import report_cli as _report

pytest.importorskip("pyarrow")
pytest.importorskip("matplotlib")


# -- what the report shows ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sine_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real run of the sine block program (:func:`program_run`), for the tests that only report it; its JSON."""
    return program_run(tmp_path_factory.mktemp("sine"))


def test_the_report_of_a_real_program_run_shows_outcome_error_cycles_events_program_and_digests(
    sine_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = sine_run
    out = tmp_path / "r.html"
    code, err = _report(capsys, str(run), "--out", str(out))
    assert code == 0, err
    page = out.read_text()
    doc = json.loads(run.read_text())
    assert "hild run report: sim / sine block /" in page
    assert "done: at home: program done" in page
    assert doc["config_sha256"] in page and doc["program_sha256"] in page
    assert "Transducer calibrations</h3><p>none recorded." in page
    # the program's segments, from the TOML recorded beside the run
    assert "amplitude = 0.002, frequency = 2.0, cycles = 6" in page
    # the sine's cycles in the per-cycle table (its full ones peak at 4 mm), the feedback's peaks near them
    rows = re.findall(r"<tr><td class='n'>(\d+)</td><td class='n'>[\d.]+</td><td class='n'>([\d.-]+)</td>"
                      r"<td class='n'>([\d.-]+)</td>", page)  # fmt: skip
    assert len(rows) >= 6
    peaks = [(float(r), float(f)) for _, r, f in rows]
    assert sum(abs(r - 4.0) < 1e-3 for r, _ in peaks) >= 4
    assert all(abs(f - r) < 0.2 for r, f in peaks)
    assert "READY -&gt; ACTIVE" in page and "run ends: done (at home: program done)" in page
    # mean |e|, max |e| and RMS of the recording, in mm
    import pyarrow.parquet as pq

    t = pq.read_table(str(run.with_suffix(".parquet")))
    e = t.column("y_m").to_numpy() - t.column("yd_m").to_numpy()
    for label, value in (("mean |e| [mm]", np.mean(np.abs(e))), ("max |e| [mm]", np.max(np.abs(e))),
                         ("RMS e [mm]", np.sqrt(np.mean(e**2)))):  # fmt: skip
        assert f"<td>{html.escape(label)}</td><td class='n'>{value * 1e3:.4f}</td>" in page
    # self-contained: every image inline, nothing fetched, no script
    assert page.count("src='data:image/png;base64,") == 2
    assert not re.search(r"(src|href)=['\"](?!data:)", page)
    assert "<script" not in page and "default-src 'none'" in page
    assert f"{out}: report of 1 run(s)" in err


def test_a_program_name_with_markup_is_escaped_everywhere(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    evil = "<script>alert(1)</script>"
    run = program_run(tmp_path, name=evil)
    out = tmp_path / "r.html"
    assert _report(capsys, str(run), "--out", str(out))[0] == 0
    page = out.read_text()
    assert "<script" not in page.lower()
    assert html.escape(evil) in page


def test_stats_and_cycles_of_a_known_run_match_what_was_recorded(tmp_path: Path) -> None:
    # 5 Hz sine of 4 mm for 2 s, the feedback at 90 % of it 10 ms later: 10 cycles, peaks 3.6 against 4 mm
    run = write_run(tmp_path, n=2000, gain=0.9, lag_s=0.01)
    rep = analyse(load_runs([str(run)]))
    t = np.arange(2000) / 1000.0
    e = 0.9 * 0.004 * np.sin(2 * np.pi * 5 * (t - 0.01)) - 0.004 * np.sin(2 * np.pi * 5 * t)
    assert rep.error_abs_sum / rep.rows == pytest.approx(np.mean(np.abs(e)))
    assert rep.error_max == pytest.approx(np.max(np.abs(e)))
    assert math.sqrt(rep.error_sq_sum / rep.rows) == pytest.approx(np.sqrt(np.mean(e**2)))
    c = rep.cycles
    assert c.n == 10
    assert np.allclose(c.ref_peak, 0.004, rtol=1e-3) and np.allclose(c.fb_peak, 0.0036, rtol=1e-3)
    assert np.allclose(c.ref_valley, -0.004, rtol=1e-3) and np.allclose(c.fb_valley, -0.0036, rtol=1e-3)
    assert not rep.decimated


def test_a_resumed_test_is_one_report_over_its_runs_in_order(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = write_run(tmp_path, "sim-t-20260101T000000Z", n=2000, faults=((1500, 5),), program="t")
    b = write_run(tmp_path, "sim-t-20260101T001000Z", n=2000, t0=3.0, program="t", start_utc="2026-01-01T00:10:00Z")
    rep = analyse(load_runs([str(a), str(b)]))
    assert rep.rows == 4000 and len(rep.boundaries) == 1
    assert rep.boundaries[0] == pytest.approx(2.0)  # the second run's time follows the first's on the test's axis
    assert rep.cycles.n == 20
    latched = [ev for ev in rep.events if ev.fault]  # marked red on the plots: the latch, not the run's end
    assert len(latched) == 1 and "fault POSITION_LIMIT" in latched[0].what and latched[0].run == 0
    assert latched[0].t == pytest.approx(1.5)
    out = tmp_path / "t.html"
    assert _report(capsys, str(a), str(b.with_suffix("")), "--out", str(out))[0] == 0
    page = out.read_text()
    assert "fault: POSITION_LIMIT" not in page and "done: back home" in page  # the last run's outcome
    assert "Grey dashed lines: the boundaries between runs." in page and "Red lines: a fault latched." in page
    # out of order, or runs of another program: refused
    code, err = _report(capsys, str(b), str(a), "--out", str(tmp_path / "x.html"))
    assert code == 2 and "give the runs in the order they ran" in err
    c = write_run(tmp_path / "other", "sim-u-20260101T002000Z", program="u", start_utc="2026-01-01T00:20:00Z",
                  doc={"program_sha256": "ef" * 32})  # fmt: skip
    code, err = _report(capsys, str(a), str(c), "--out", str(tmp_path / "x.html"))
    assert code == 2 and "one test (one rig, one program)" in err
    assert not (tmp_path / "x.html").exists()



def test_the_events_of_a_run_that_controlled_no_row_are_at_its_place_on_the_test_s_axis(tmp_path: Path) -> None:
    """A run of a test that faulted before its first controlled row (its telemetry rows only) takes no time on
    the test's axis: its events are where it lies between the runs around it, not at the daemon's clock."""
    import pyarrow.parquet as pq

    a = write_run(tmp_path, "sim-t-20260101T000000Z", n=2000, faults=((1500, 5),), program="t")
    b = write_run(tmp_path, "sim-t-20260101T001000Z", n=50, t0=600.0, faults=((10, 5),), program="t",
                  start_utc="2026-01-01T00:10:00Z")  # fmt: skip
    recording = b.with_suffix(".parquet")
    pq.write_table(pq.read_table(str(recording)).slice(0, 0), str(recording))
    from hild.app.runrecord import events_table

    pq.write_table(events_table([(600.005, 105, 0, 1, 0, "program", "e", "cycles", "stop", "r")]),
                   str(tmp_path / "sim-t-20260101T001000Z.events.parquet"))  # fmt: skip
    doc = json.loads(b.read_text())
    b.write_text(json.dumps({**doc, "controlled_rows": 0, "events": {"rows": 1, "dropped": 0},
                             "files": [*doc["files"], "sim-t-20260101T001000Z.events.parquet"]}))  # fmt: skip
    c = write_run(tmp_path, "sim-t-20260101T002000Z", n=2000, t0=900.0, program="t", start_utc="2026-01-01T00:20:00Z")
    rep = analyse(load_runs([str(a), str(b), str(c)]))
    assert rep.boundaries == pytest.approx([2.0, 2.0]) and rep.duration_s == pytest.approx(4.0)
    of_b = [ev for ev in rep.events if ev.run == 1]
    assert len(of_b) == 3 and any(ev.fault for ev in of_b)  # its start, its fault, its end
    assert all(ev.t == pytest.approx(2.0) for ev in of_b), [(ev.t, ev.what) for ev in of_b]
    (fired,) = rep.program_events
    assert fired.run == 1 and fired.t == pytest.approx(2.0)


# -- turning points ---------------------------------------------------------------------------------------------------


def test_noise_below_the_hysteresis_makes_no_turning_point() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(4000) / 1000.0
    x = 0.004 * np.sin(2 * np.pi * 2 * t) + 0.0002 * rng.standard_normal(t.size)
    tp = Turning(0.002)
    tp.feed(t.tolist(), x.tolist())
    peaks, valleys = tp.arrays(True)[1], tp.arrays(False)[1]
    assert len(peaks) == 8 and len(valleys) == 8
    assert np.all(peaks > 0.0035) and np.all(valleys < -0.0035)


@settings(max_examples=60)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=300),
    st.floats(0.01, 0.5),
    st.integers(1, 50),
)
def test_turning_points_alternate_clear_the_hysteresis_and_do_not_depend_on_the_batches(
    xs: list[float], h: float, chunk: int
) -> None:
    whole = Turning(h)
    whole.feed(list(range(len(xs))), xs)
    parts = Turning(h)
    for i in range(0, len(xs), chunk):
        parts.feed(list(range(i, min(i + chunk, len(xs)))), xs[i : i + chunk])
    assert list(whole.v) == list(parts.v) and list(whole.t) == list(parts.t)
    kinds = list(whole.peak)
    assert all(a != b for a, b in zip(kinds, kinds[1:], strict=False))
    v = list(whole.v)
    assert all((a - b if k else b - a) >= h for a, b, k in zip(v, v[1:], kinds, strict=False))
    for tt, vv in zip(whole.t, whole.v, strict=True):
        assert xs[int(tt)] == vv  # a turning point is a sample, at its own time


# -- bounded memory ---------------------------------------------------------------------------------------------------


def test_a_million_row_run_is_streamed_in_bounded_memory_and_its_decimation_keeps_every_peak(tmp_path: Path) -> None:
    n = 1_000_000
    # one spike of 2 mm on the feedback, a single row: the decimated plot must still show it
    run = write_run(tmp_path, n=n, frequency=10.0, row_group=1 << 17, spike=(n // 3, 0.002))
    import pyarrow.parquet as pq

    table = pq.read_table(str(run.with_suffix(".parquet")), columns=["y_m", "yd_m"])
    y = table.column("y_m").to_numpy()
    assert np.count_nonzero(y > 0.9 * 0.004 + 0.001) == 1  # the spike, in the recording as written
    whole = 6 * 8 * n  # the six columns as float64: 48 MB
    tracemalloc.start()
    try:
        rep = analyse(load_runs([str(run)]))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < whole / 2, f"{peak / 1e6:.1f} MB traced for {whole / 1e6:.0f} MB of columns"
    assert rep.decimated and rep.signals["y"].buckets == BUCKETS
    assert np.nanmax(rep.signals["y"].hi) == pytest.approx(1e3 * y.max())  # mm
    assert np.nanmax(rep.signals["e"].hi) == pytest.approx(1e3 * (y - table.column("yd_m").to_numpy()).max())
    assert rep.cycles.n == 10_000
    from hild.app.reportpage import TABLE_CYCLES, render

    page = render(rep)
    assert f"{n} rows drawn as the minimum and maximum of each of {BUCKETS} buckets" in page
    assert f"10000 cycles: the first and last {TABLE_CYCLES // 2} are listed" in page
    assert len(page) < 2_000_000


# -- hostile run records ----------------------------------------------------------------------------------------------


def _corrupt(name: str, run: Path, tmp: Path) -> list[str]:
    """Make the run ``run`` hostile in the way ``name`` says; returns the RUN arguments."""
    stem = run.name[: -len(".json")]
    rec = run.with_suffix(".parquet")
    doc = json.loads(run.read_text())

    def put(**kw: object) -> None:
        run.write_text(json.dumps({**doc, **kw}))

    if name == "json-missing":
        run.unlink()
    elif name == "recording-missing":
        rec.unlink()
    elif name == "rows-missing":
        run.with_name(stem + ".rows.parquet").unlink()
    elif name == "recording-truncated":
        rec.write_bytes(rec.read_bytes()[: rec.stat().st_size // 2])
    elif name == "recording-garbage":
        rec.write_bytes(os.urandom(5000))
    elif name == "recording-empty-file":
        rec.write_bytes(b"")
    elif name == "rows-garbage":
        run.with_name(stem + ".rows.parquet").write_bytes(b"PAR1" + os.urandom(100) + b"PAR1")
    elif name == "json-garbage":
        run.write_bytes(os.urandom(300))
    elif name == "json-not-object":
        run.write_text("[1, 2, 3]")
    elif name == "json-nan":
        run.write_text(run.read_text().replace('"rate_hz": 1000.0', '"rate_hz": NaN'))
    elif name == "json-huge-int":
        run.write_text(run.read_text().replace('"rows": 3000', '"rows": ' + "9" * 5000))
    elif name == "json-deep":
        run.write_text("[" * 100_000 + "]" * 100_000)
    elif name == "json-too-big":
        run.write_text(json.dumps({**doc, "pad": "x" * (2 << 20)}))
    elif name == "rows-wrong-type":
        put(rows="3000")
    elif name == "rows-bool":
        put(controlled_rows=True)
    elif name == "rows-negative":
        put(rows_lost=-1)
    elif name == "rows-huge":
        put(end_cycle=2**70)
    elif name == "rate-wrong":
        put(rate_hz=1e300)
    elif name == "program-list":
        put(program=["demo"])
    elif name == "sha-garbage":
        put(config_sha256="not a digest")
    elif name == "format-other":
        put(format="hild-run 99")
    elif name == "files-not-list":
        put(files={"a": 1})
    elif name == "drive-nested":
        put(drive_files=[{"source": {"nested": [1]}}])
    elif name == "traversal-dotdot":
        put(files=[f"../{stem}.parquet", *doc["files"]])
    elif name == "traversal-absolute":
        put(files=["/etc/passwd", *doc["files"]])
    elif name == "traversal-other-stem":
        put(files=["sim-other-20260101T000000Z.parquet", *doc["files"]])
    elif name == "traversal-odd-kind":
        put(files=[f"{stem}.parquet/../../../etc/shadow", *doc["files"]])
    elif name == "recording-not-listed":
        put(files=[f"{stem}.rows.parquet"])
    elif name == "json-symlink":
        target = tmp / "elsewhere.json"
        target.write_text(run.read_text())
        run.unlink()
        run.symlink_to(target)
    elif name == "recording-symlink":
        target = tmp / "elsewhere.parquet"
        rec.rename(target)
        rec.symlink_to(target)
    elif name == "recording-fifo":
        rec.unlink()
        os.mkfifo(rec)
    elif name == "recording-rows-differ":
        put(controlled_rows=2999)
    elif name == "zero-rows":
        path = write_run(tmp / "zero", stem, n=0)
        return [str(path)]
    elif name in ("nan-row", "huge-value", "time-back", "wrong-column-type", "column-missing"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        t = pq.read_table(str(rec))
        col = {"nan-row": "p1_Pa", "huge-value": "y_m", "time-back": "t_s"}.get(name, "u_V")
        v = t.column(col).to_numpy().copy()
        if name == "nan-row":
            v[1234] = np.nan
        elif name == "huge-value":
            v[77] = 1e300
        elif name == "time-back":
            v[2000] = 0.0
        i = t.schema.get_field_index(col)
        if name == "wrong-column-type":
            t = t.set_column(i, col, pa.array(["x"] * len(v)))
        elif name == "column-missing":
            t = t.remove_column(i)
        else:
            t = t.set_column(i, col, pa.array(v))
        pq.write_table(t, str(rec))
    elif name == "program-garbage":
        run.with_name(stem + ".toml").write_bytes(b"\xff\xfe[[[" + os.urandom(200))
    elif name == "program-deep":
        run.with_name(stem + ".toml").write_text("x = " + "[" * 200 + "]" * 200 + "\n")
    elif name == "program-symlink":
        prog = run.with_name(stem + ".toml")
        (tmp / "elsewhere.toml").write_text(prog.read_text())
        prog.unlink()
        prog.symlink_to(tmp / "elsewhere.toml")
    elif name == "run-is-directory":
        (tmp / "d.json").mkdir()
        return [str(tmp / "d.json")]
    else:
        raise AssertionError(name)
    return [str(run)]


HOSTILE = [
    ("json-missing", "no such run record"),
    ("recording-missing", "the run's recording is missing (listed in its JSON)"),
    ("rows-missing", "the run's telemetry rows is missing"),
    ("recording-truncated", "not a readable Parquet file"),
    ("recording-garbage", "not a readable Parquet file"),
    ("recording-empty-file", "not a readable Parquet file"),
    ("rows-garbage", "not a readable Parquet file"),
    ("json-garbage", "not UTF-8 text"),
    ("json-not-object", "a run record is a JSON object, got list"),
    ("json-nan", "NaN is not a JSON number"),
    ("json-huge-int", "not a run record's JSON"),
    ("json-deep", "nested too deeply"),
    ("json-too-big", "bytes, more than the 1048576-byte bound"),
    ("rows-wrong-type", "key 'rows': expected an integer, got str"),
    ("rows-bool", "key 'controlled_rows': expected an integer, got bool"),
    ("rows-negative", "key 'rows_lost' = -1: outside [0, 2**63 - 1]"),
    ("rows-huge", "key 'end_cycle' = 1180591620717411303424: outside"),
    ("rate-wrong", "key 'rate_hz': expected a number in [1, 1e6] Hz"),
    ("program-list", "key 'program': expected a string, got list"),
    ("sha-garbage", "key 'config_sha256': expected 64 hexadecimal digits"),
    ("format-other", "key 'format' = 'hild-run 99': expected 'hild-run 1'"),
    ("files-not-list", "key 'files': expected a list"),
    ("drive-nested", "drive_files[0].source: expected a string or a finite number"),
    ("traversal-dotdot", "not a file of this run"),
    ("traversal-absolute", "files[0] = '/etc/passwd': not a file of this run"),
    ("traversal-other-stem", "not a file of this run"),
    ("traversal-odd-kind", "not a file of this run"),
    ("recording-not-listed", "does not list the run's recording"),
    ("json-symlink", "is a symbolic link"),
    ("recording-symlink", "the run's recording is a symbolic link: refused"),
    ("recording-fifo", "the run's recording is not a regular file"),
    ("recording-rows-differ", "3000 rows, but the run's JSON says 2999: a truncated or replaced file"),
    ("zero-rows", "the run recorded no controlled rows: nothing to report"),
    ("nan-row", "column p1_Pa, row 1234: nan is not a finite value"),
    ("huge-value", "column y_m, row 77: 1e+300 is not a finite value within +-10"),
    ("time-back", "column t_s goes back in time"),
    ("wrong-column-type", "column u_V is string, expected numbers"),
    ("column-missing", "has no column u_V"),
    ("program-garbage", "not UTF-8 text"),
    ("program-deep", "refused before parsing"),
    ("program-symlink", "the run's program file is a symbolic link: refused"),
    ("run-is-directory", "is a directory"),
]


@pytest.mark.parametrize(("name", "message"), HOSTILE, ids=[h[0] for h in HOSTILE])
def test_a_hostile_run_record_is_refused_in_one_line_exit_2_nothing_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, message: str
) -> None:
    runs = tmp_path / "runs"
    run = write_run(runs, n=3000, program_toml='[program]\nname = "p"\n')
    argv = _corrupt(name, run, tmp_path)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code, err = _report(capsys, *argv, "--out", str(out_dir / "r.html"))
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("hild report: error: "), err
    assert message in lines[0]
    assert list(out_dir.iterdir()) == []  # nothing written, not even a temporary file


def test_a_program_file_of_an_odd_shape_is_shown_as_data_not_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    odd = 'program = 3\nsegments = "<b>not a list</b>"\n'
    run = write_run(tmp_path, program_toml=odd)
    out = tmp_path / "r.html"
    assert _report(capsys, str(run), "--out", str(out))[0] == 0
    page = out.read_text()
    assert "not a list of segments: str" in page and "&lt;b&gt;not a list&lt;/b&gt;" in page and "<b>not" not in page


def test_calibrations_a_run_records_are_listed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = [{"transducer": "load cell", "serial": "LC-<1>", "due": "2027-01-01", "scale": 2.5e-3}]
    run = write_run(tmp_path, doc={"calibrations": cal})
    out = tmp_path / "r.html"
    assert _report(capsys, str(run), "--out", str(out))[0] == 0
    page = out.read_text()
    assert "none recorded" not in page and "LC-&lt;1&gt;" in page and "0.0025" in page


def test_a_pdf_without_chromium_is_refused_before_anything_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import hild.app.reportpage as page

    monkeypatch.setattr(page, "chromium", lambda: None)
    run = write_run(tmp_path)
    code, err = _report(capsys, str(run), "--out", str(tmp_path / "r.html"), "--pdf", str(tmp_path / "r.pdf"))
    assert code == 2 and "--pdf " in err and "needs Chromium" in err
    assert not (tmp_path / "r.html").exists() and not (tmp_path / "r.pdf").exists()


def test_a_refused_output_is_said_before_any_run_is_read(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _report(capsys, str(tmp_path / "none.json"), "--out", str(tmp_path / "r.txt"))
    assert code == 2 and "--out " in err and "expected a .html or .htm path" in err
    code, err = _report(capsys, str(tmp_path / "none.json"), "--out", str(tmp_path / "nodir" / "r.html"))
    assert code == 2 and "does not exist" in err


# -- rendered by Chromium -------------------------------------------------------------------------------------------

def _ink(img: np.ndarray, color: tuple[int, int, int], tol: int = 40) -> int:
    """Pixels of ``img`` (H x W x 3) within ``tol`` of ``color``."""
    return int(np.sum(np.all(np.abs(img.astype(int) - np.array(color)) <= tol, axis=2)))


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian: apt-get install chromium)")
def test_chromium_renders_the_report_with_its_plots_and_prints_it_to_pdf(
    sine_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = sine_run
    page, pdf = tmp_path / "r.html", tmp_path / "r.pdf"
    code, err = _report(capsys, str(run), "--out", str(page), "--pdf", str(pdf))
    assert code == 0, err
    img = screenshot(tmp_path, page, 1280, 2000)
    assert img.shape == (2000, 1280, 3)
    # the title: dark ink in the top band
    assert _ink(img[:60], (17, 17, 17), tol=80) > 500
    # the plots: the lines of each signal drawn in their colours (position, error, command, pressures)
    for name, color in (("position", (31, 119, 180)), ("error", (148, 103, 189)), ("command", (44, 160, 44)),
                        ("P1", (214, 39, 40)), ("P2", (255, 127, 14))):  # fmt: skip
        assert _ink(img, color) > 300, f"no {name} line in the screenshot"
    # and the plot region is a picture, not a blank: rows below the summary vary
    band = img[600:1600].astype(float)
    assert band.std() > 20 and len(np.unique(band.reshape(-1, 3), axis=0)) > 200
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF-") and b"%%EOF" in data[-1024:]
    pages = re.findall(rb"/Type\s*/Page\b", data)
    counts = [int(m) for m in re.findall(rb"/Count\s+(\d+)", data)]
    assert len(pages) >= 1 or (counts and max(counts) >= 1)
