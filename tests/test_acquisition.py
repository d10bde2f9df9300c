"""A program's [acquisition]: its schema against hostile values, and the tables a recorded run gets beside it
(peaks, crossings, decimated, captures), computed by the run recorder from the run's rows."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hild.app.acquisition import tables
from hild.errors import ProgramError
from hild.model.program import program_from_dict
from hild.model.segments import Acquisition, Captures
from hild.telemetry.schema import DTYPE
from tests.report_support import program_run, read_both

_BASE: dict[str, Any] = {"program": {"name": "x"}, "segments": [{"type": "hold", "seconds": 1.0}]}


@pytest.mark.parametrize(
    ("acq", "says"),
    [
        ({"peak_valley": "yes"}, "acquisition: peak_valley = 'yes': must be a valid boolean"),
        ({"peak_valley": 1}, "acquisition: peak_valley = 1: must be a valid boolean"),
        ({"level_crossings": [0.001, math.nan]}, "acquisition: level_crossings[1] = nan: must be a finite number [m]"),
        ({"level_crossings": [math.inf]}, "acquisition: level_crossings[0] = inf: must be a finite number [m]"),
        ({"level_crossings": [0.001, 3.0]}, "level_crossings[1] = 3.0: must be less than or equal to 0.5 [m]"),
        ({"level_crossings": "a"}, "acquisition: level_crossings = 'a': must be a valid list [m]"),
        ({"level_crossings": [[0.1]]}, "acquisition: level_crossings[0] = [0.1]: must be a valid number [m]"),
        ({"level_crossings": [0.0] * 100}, "acquisition: level_crossings = a list of 100: List should have at most 64"),
        ({"decimate": 0}, "acquisition: decimate = 0: must be greater than or equal to 2 [rows]"),
        ({"decimate": 1.5}, "acquisition: decimate = 1.5: must be a valid integer [rows]"),
        ({"decimate": 10**30}, "decimate = 1000000000000000000000000000000: must be less than or equal to 1000000"),
        ({"decimate": "10"}, "acquisition: decimate = '10': must be a valid integer [rows]"),
        ({"hysteresis": 0.0}, "acquisition: hysteresis = 0.0: must be greater than 0 [x amplitude]"),
        ({"crossing_hysteresis": -1.0}, "acquisition: crossing_hysteresis = -1.0: must be greater than 0 [m]"),
        ({"captures": {"on": "x"}}, "acquisition.captures: on = 'x': must be 'event' or 'fault'"),
        ({"captures": {"pre": 0.1}}, "acquisition.captures: missing key 'on'"),
        ({"captures": {"on": "fault", "pre": math.inf}}, "acquisition.captures: pre = inf: must be a finite number"),
        ({"captures": {"on": "fault", "post": 1e9}}, "post = 1000000000.0: must be less than or equal to 60 [s]"),
        ({"captures": {"on": "fault", "pre": -1}}, "acquisition.captures: pre = -1: must be greater than or equal"),
        ({"captures": {"on": "fault", "pre": {"a": {"b": [1]}}}}, "pre = {'a': {'b': [1]}}: must be a valid number"),
        ({"captures": {"on": "fault", "bogus": 1}},
         "acquisition.captures: unknown key 'bogus' (known keys here: event, on"),
        ({"captures": {"on": "event", "event": ""}}, "acquisition.captures: event = '': String should have at least 1"),
        ({"captures": {"on": "event", "event": "x" * 10_000}}, "captures: event = 'xxxxxxxx"),
        ({"captures": {"on": "event", "event": 5}}, "acquisition.captures: event = 5: must be a valid string"),
        ({"captures": {"on": "event", "event": ["a"]}}, "acquisition.captures: event = ['a']: must be a valid string"),
        ({"captures": {"on": "event", "event": {"a": {"b": [1]}}}}, "captures: event = {'a': {'b': [1]}}: must be a"),
        ({"captures": {"on": "event", "event": math.nan}}, "acquisition.captures: event = nan: must be a valid string"),
        ({"captures": {"on": "fault", "event": "ten"}}, "acquisition: captures: event = 'ten' takes on = 'event'"),
        ({"captures": {"on": "event", "event": "nine"}},
         "acquisition.captures: event = 'nine': no event of the program has this name or condition (its events: none)"),
        ({"captures": [1]}, "acquisition: captures = [1]: must be a valid dictionary"),
        ({"bogus": 1}, "acquisition: unknown key 'bogus' (known keys here: captures, crossing_hysteresis, decimate"),
        (5, "acquisition = 5: must be a valid dictionary"),
        ("x" * 10_000, "acquisition = 'xxxxxxxx"),
        ({"x" * 100_000: 1}, "acquisition: unknown key"),
    ],
)
def test_a_bad_acquisition_table_is_refused_naming_the_key(acq: Any, says: str) -> None:
    with pytest.raises(ProgramError) as err:
        program_from_dict({**_BASE, "acquisition": acq})
    assert says in str(err.value)
    assert len(str(err.value)) < 600  # a huge value is not echoed whole


def test_a_good_acquisition_table_is_kept_and_none_stores_nothing_more() -> None:
    acq = {"peak_valley": True, "level_crossings": [0.001], "decimate": 5, "captures": {"on": "event"}}
    p = program_from_dict({**_BASE, "acquisition": acq})
    assert p.acquisition == Acquisition(
        peak_valley=True, level_crossings=[0.001], decimate=5, captures=Captures(on="event", pre=0.5, post=0.5)
    )
    assert tables(np.zeros(10, DTYPE), program_from_dict(_BASE).acquisition) == {}


_ACQ = """
[acquisition]
peak_valley = true
level_crossings = [0.002]
decimate = 10
captures = { on = "event", pre = 0.1, post = 0.2 }
"""


def test_a_recorded_run_has_its_peaks_crossings_decimated_rows_and_captures_beside_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pyarrow.parquet as pq

    def in_the_daemon(*_: Any) -> None:
        raise AssertionError("the acquisition tables were computed in the daemon's process")

    monkeypatch.setattr("hild.app.acquisition.tables", in_the_daemon)  # a process of their own computes them

    path = program_run(tmp_path, "acq", _ACQ)
    runs = path.parent
    doc = json.loads(path.read_text())
    stem = path.name.removesuffix(".json")
    rows = pq.read_table(str(runs / f"{stem}.rows.parquet")).to_pydict()
    for name in ("peaks", "crossings", "decimated", "captures"):
        assert f"{stem}.{name}.parquet" in doc["files"]
    assert doc["acquisition"]["settings"]["decimate"] == 10

    peaks = read_both(runs / f"{stem}.peaks.parquet")
    assert set(peaks) == {"cycle", "segment", "peak", "t_peak", "valley", "t_valley", "target_peak", "target_valley"}
    assert peaks["target_peak"] == pytest.approx([0.004] * len(peaks["peak"]), abs=1e-12)  # the sine's, as programmed
    assert peaks["target_valley"] == pytest.approx([0.0] * len(peaks["peak"]), abs=1e-12)
    assert set(peaks["segment"]) == {2} and 4 <= len(peaks["peak"]) <= 6  # 6 cycles, faded in and out
    for k in range(len(peaks["peak"])):  # the sine about 2 mm, 2 mm amplitude: peaks at 4 mm, valleys at 0, within 0.1 mm
        assert peaks["peak"][k] == pytest.approx(0.004, abs=1e-4)
        assert peaks["valley"][k] == pytest.approx(0.0, abs=1e-4)
        assert peaks["t_valley"][k] > peaks["t_peak"][k]
    assert peaks["cycle"] == sorted(peaks["cycle"]) and peaks["cycle"][-1] <= doc["counters"]["total_cycles"]
    assert doc["acquisition"]["rows"]["peaks"] == len(peaks["peak"])

    cross = read_both(runs / f"{stem}.crossings.parquet")
    assert set(cross) == {"t", "cycle", "segment", "level", "direction"}
    sine = [d for d, s in zip(cross["direction"], cross["segment"], strict=True) if s == 2]
    assert len(sine) >= 10 and all(a != b for a, b in zip(sine, sine[1:], strict=False))  # up, down, up...
    assert set(cross["level"]) == {0.002}
    assert cross["t"] == sorted(cross["t"])

    dec = read_both(runs / f"{stem}.decimated.parquet")
    assert dec["cycle"] == rows["cycle"][::10] and "segment" in dec and "cycle_count" in dec

    cap = read_both(runs / f"{stem}.captures.parquet")
    assert {"capture", "trigger", "trigger_cycle", "segment", "cycle_count", "y", "t"} <= set(cap)
    names = list(dict.fromkeys(cap["trigger"]))
    assert names == ["segment 1", "segment 2", "segment 3", "end"]  # each segment's start, the program's end

    from hild.cli import main  # the record with its acquisition files is still one `hild report` reads

    assert main(["report", str(path), "--out", str(tmp_path / "r.html")]) == 0
    for k in set(cap["capture"]):
        t = [ti for ti, c in zip(cap["t"], cap["capture"], strict=True) if c == k]
        assert t[-1] - t[0] <= 0.3 + 1e-6 and len(t) >= 100  # 0.1 s before, 0.2 s after (fewer at the run's end)


def _rows(n: int = 2000) -> np.ndarray:
    rows = np.zeros(n, DTYPE)
    rows["cycle"] = np.arange(n) + 50
    rows["t"] = rows["cycle"] / 1000.0
    rows["y"] = 0.001 * np.sin(2 * np.pi * 5.0 * rows["t"])
    rows["yd"] = rows["y"]
    rows["segment"] = 1
    return rows


def test_a_fault_capture_is_the_window_around_the_first_faulted_row() -> None:
    rows = _rows()
    rows["fault"][1200:] = 7
    got = tables(rows, Acquisition(captures=Captures(on="fault", pre=0.1, post=0.05)))["captures"]
    assert set(got["trigger"].tolist()) == {"fault"} and set(got["trigger_cycle"].tolist()) == {1250}
    assert got["cycle"][0] == 1150 and got["cycle"][-1] == 1300
    none = tables(_rows(), Acquisition(captures=Captures(on="fault")))["captures"]
    assert none["capture"].size == 0 and "cycle_count" in none


def test_noise_about_a_level_is_one_crossing_and_a_flat_reference_has_no_cycles() -> None:
    rows = _rows()
    rows["y"][:] = 0.0005 + 2e-6 * np.sin(np.arange(rows.size))  # jitter about the level
    rows["y"][1000:] = 0.002
    rows["yd"][:] = 0.0005
    got = tables(rows, Acquisition(peak_valley=True, level_crossings=[0.0005, 0.001]))
    assert got["crossings"]["direction"].tolist() == ["up"]
    assert got["crossings"]["level"].tolist() == [0.001]
    assert got["peaks"]["peak"].size == 0


def test_the_acquisition_table_in_the_operating_doc_is_a_valid_one() -> None:
    import re
    import tomllib

    doc = (Path(__file__).resolve().parents[1] / "docs" / "operating.md").read_text()
    (block,) = [b for b in re.findall(r"```toml\n(.*?)```", doc, re.S) if b.startswith("[acquisition]")]
    p = program_from_dict({**_BASE, **tomllib.loads(block)})
    assert p.acquisition.peak_valley and p.acquisition.decimate == 10 and p.acquisition.captures is not None


def test_acquisition_tables_that_cannot_be_made_leave_the_run_s_other_files_and_say_why(tmp_path: Path) -> None:
    from hild.app.runrecord import _acquire
    from hild.model.reference import follow
    from hild.daemon.operation import ProgramRun
    from hild.model.trajectories import Sine

    ref = follow(Sine(0.001, 1.0), name="p", home=0.0, stop_velocity=0.01, acceleration=0.5)
    prog = ProgramRun("p", ref, acquisition=Acquisition(peak_valley=True))
    got = _acquire(tmp_path / "no-such-run", prog)
    assert set(got) == {"error"} and "exit 1" in got["error"] and "no-such-run.rows.parquet" in got["error"]


def test_in_force_control_the_peaks_are_the_measured_force_s() -> None:
    rows = _rows()
    rows["yd"] = np.nan
    rows["fd"] = 1000.0 + 500.0 * np.sin(2 * np.pi * 5.0 * rows["t"])
    rows["force"] = rows["fd"] * 0.98 + 3.0 * np.sin(7.7 * np.arange(rows.size))  # short by 2 %, a little noise
    rows["cycle_count"] = np.arange(rows.size) // 200
    got = tables(rows, Acquisition(peak_valley=True), "force")["peaks"]
    assert got["peak"].size >= 8
    assert np.allclose(got["peak"], 1470.0, atol=5.0) and np.allclose(got["valley"], 490.0, atol=5.0)
    assert (np.diff(got["cycle"].astype(np.int64)) >= 0).all() and set(got["segment"].tolist()) == {1}


def test_each_acquisition_table_is_fsynced_before_its_rename_and_the_directory_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The run's JSON, written after them, names these tables: a power cut must not leave it naming empty ones."""
    import os
    import stat

    import pyarrow as pa
    import pyarrow.parquet as pq

    from hild.app import acquisition

    rows = _rows()
    rows_path = tmp_path / "run.rows.parquet"
    pq.write_table(pa.table({name: rows[name] for name in rows.dtype.names or ()}), str(rows_path))
    order: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        kind = "dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync"
        order.append((kind, os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))))
        real_fsync(fd)

    def replace(src: Any, dst: Any) -> None:
        real_replace(src, dst)
        order.append(("rename", os.path.basename(dst)))

    monkeypatch.setattr(acquisition.os, "fsync", fsync)
    monkeypatch.setattr(acquisition.os, "replace", replace)
    counts = acquisition.write_tables(str(rows_path), Acquisition(peak_valley=True, decimate=10), "position",
                                      str(tmp_path / "run"))  # fmt: skip
    monkeypatch.undo()
    assert set(counts) == {"peaks", "decimated"}
    for name in (f"run.{table}.parquet" for table in counts):
        renamed = order.index(("rename", name))
        assert ("fsync", f".{name}.tmp") in order[:renamed], name
        assert ("dir", tmp_path.name) in order[renamed:], name
