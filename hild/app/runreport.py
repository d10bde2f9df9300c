"""What the report of a recorded run shows (``hild report``), read from the files :mod:`hild.app.runrecord` wrote.

A run is named by its JSON (``<rig>-<program>-<UTC>.json``, or that path without ``.json``); several runs of one
test (a test resumed after a fault) are given in order and reported as one test, on one time axis with the run
boundaries marked. Everything is read as data and checked before use:

* the JSON is read bounded (:data:`MAX_JSON_BYTES`), a symbolic link refused, every key it is used for checked
  for its type and range (a NaN, an ``Infinity``, a 5000-digit integer, a list where a string goes: refused);
* the files it names must be this run's own (``<stem>.parquet``, ``<stem>.rows.parquet``, ``<stem>.toml``,
  ``<stem>.drive<k>.<ext>``) beside it: a name with a directory part, ``..`` or another stem is refused, and each
  file is opened without following a symbolic link and read as the regular file that was opened;
* the recordings are streamed in batches of :data:`BATCH_ROWS` rows, every value checked finite and within
  :data:`PLAUSIBLE`, their row counts checked against the JSON's;
* a run's events table (``<stem>.events.parquet``: its program events and detector trips) and its acquisition's
  peak/valley table (``<stem>.peaks.parquet``, with the segments' targets) are read the same way where the JSON
  lists them: their rows numbering what the JSON says (``events.rows``, ``acquisition.rows.peaks``), every number
  finite and in range, every string bounded and without NUL.

Memory is bounded whatever the length of the run: the plots get each signal's minimum and maximum per one of
:data:`BUCKETS` buckets of consecutive rows (so a peak is never lost to the decimation), the statistics are sums,
and the turning points are kept (at most :data:`MAX_TURNING` per signal) with the events (at most
:data:`MAX_EVENTS`). Nothing here writes a file: :mod:`hild.app.reportpage` renders what :func:`analyse` returns.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
from array import array
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from drivers.states import HildState
from hild.app.runrecord import FORMAT
from hild.configcore import parse_toml, read_bounded
from hild.configcore import InputFileError
from hild.daemon.supervisor import Fault
from hild.errors import RunRecordError
from hild.model.program import MAX_PROGRAM_BYTES

#: Largest run JSON read [bytes] (the recorder writes about 1 KB).
MAX_JSON_BYTES = 1 << 20
#: Most runs one report covers.
MAX_RUNS = 100
#: Most rows over all runs of one report (2.8 h at 10 kHz, 28 h at 1 kHz): the report streams them, so this
#: bounds its time (about a microsecond a row), not its memory.
MAX_ROWS = 100_000_000
#: Most rows in one Parquet row group: a row group is decompressed whole (8 columns x 8 B x 4M: 256 MB at most).
MAX_GROUP_ROWS = 4 << 20
#: Rows read at a time.
BATCH_ROWS = 1 << 16
#: Buckets of consecutive rows a plotted signal is decimated to (its min and max in each): about a pixel each.
BUCKETS = 1200
#: Most turning points kept per signal, most events kept.
MAX_TURNING = 2_000_000
MAX_EVENTS = 500
#: Longest string of the JSON shown, most entries of its lists.
MAX_TEXT = 4096
MAX_LIST = 1000
#: Smallest hysteresis of the turning points [m] (below the position sensor's noise a reversal is not a cycle).
MIN_HYSTERESIS = 1e-5
#: Share of the reference's range the turning points' hysteresis is by default.
HYSTERESIS_SHARE = 0.05

#: The controlled recording's columns (``<stem>.parquet``) and the bound of each one's magnitude: no recorded run
#: holds more (a time past 10^7 s, a command of 100 V, a position of 10 m, a pressure of 1 GPa is a broken file).
PLAUSIBLE: dict[str, float] = {"t_s": 1e7, "u_V": 100.0, "y_m": 10.0, "p1_Pa": 1e9, "p2_Pa": 1e9, "yd_m": 10.0}
#: A run in force control: its controlled rows are the telemetry rows whose ``fd`` is set (``yd`` is NaN there), read
#: from ``<stem>.rows.parquet`` as (row column, the recording's name it stands for, its bound): the measured force
#: is the feedback, ``fd`` the reference [N] (a load of 10 MN is a broken file).
FORCE_COLUMNS: tuple[tuple[str, str, float], ...] = (
    ("t", "t_s", 1e7), ("u", "u_V", 100.0), ("force", "y_m", 1e7), ("p1", "p1_Pa", 1e9), ("p2", "p2_Pa", 1e9),
    ("fd", "yd_m", 1e7),
)  # fmt: skip
#: The controlled quantity of each mode: its name, the unit a report shows it in and that unit's scale.
QUANTITY: dict[str, tuple[str, str, float]] = {"position": ("position", "mm", 1e3), "force": ("force", "N", 1.0)}
#: Smallest hysteresis of the turning points of a force [N] (the load cell's noise is a few newtons).
MIN_FORCE_HYSTERESIS = 1.0
#: The telemetry rows' columns the events are read from (``<stem>.rows.parquet``).
EVENT_COLUMNS = ("cycle", "t", "state", "fault")

_HEX64 = re.compile(r"[0-9a-f]{64}")
_FILE_OF_RUN = re.compile(
    r"\.(parquet|rows\.parquet|toml|drive\d{1,3}\.(csv|parquet)|(peaks|crossings|decimated|captures|events)\.parquet)"
)
_STRINGS = (
    "rig", "program", "program_source", "program_sha256", "config", "config_sha256", "start_utc", "end_utc",
    "outcome", "reason",
)  # fmt: skip
_COUNTS = ("start_cycle", "end_cycle", "rows", "controlled_rows", "rows_lost")


@dataclass
class Run:
    """One run's JSON, checked, and the real paths of its files."""

    json_path: Path
    stem: str
    doc: dict[str, object]
    recording: Path
    rows: Path | None
    program: Path | None
    calibrations: list[dict[str, str]]
    #: the run's events table and its acquisition's peak/valley table, where it has them
    events: Path | None = None
    peaks: Path | None = None

    @property
    def name(self) -> str:
        return self.stem


@dataclass
class Decimated:
    """A signal over the report's rows: its min and max per bucket of consecutive rows, with the bucket's first
    and last time (NaN where a bucket got no row)."""

    buckets: int
    x0: np.ndarray
    x1: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def empty(cls, buckets: int) -> Decimated:
        nan = np.full(buckets, np.nan)
        return cls(buckets, nan.copy(), nan.copy(), np.full(buckets, np.inf), np.full(buckets, -np.inf))

    def add(self, index: np.ndarray, x: np.ndarray, v: np.ndarray, total: int) -> None:
        b = index * self.buckets // total
        starts = np.concatenate(([0], np.flatnonzero(np.diff(b)) + 1))
        ids = b[starts]
        ends = np.concatenate((starts[1:], [len(b)])) - 1
        self.lo[ids] = np.minimum(self.lo[ids], np.minimum.reduceat(v, starts))
        self.hi[ids] = np.maximum(self.hi[ids], np.maximum.reduceat(v, starts))
        first = np.isnan(self.x0[ids])
        self.x0[ids[first]] = x[starts[first]]
        self.x1[ids] = x[ends]

    def polyline(self) -> tuple[np.ndarray, np.ndarray]:
        """The envelope as one line: each bucket's min then max (a band one bucket wide where the signal moved)."""
        ok = np.isfinite(self.x0)
        xs = np.column_stack((self.x0[ok], self.x1[ok])).ravel()
        ys = np.column_stack((self.lo[ok], self.hi[ok])).ravel()
        return xs, ys


class Turning:
    """Turning points (peaks and valleys) of a signal fed in order, with a hysteresis: a peak is confirmed when
    the signal has fallen ``hysteresis`` below its maximum since the last valley (and the other way round), so
    noise smaller than the hysteresis never makes a cycle. The signal's first extreme is not a turning point."""

    def __init__(self, hysteresis: float, limit: int = MAX_TURNING) -> None:
        self.h = hysteresis
        self.limit = limit
        self.t = array("d")
        self.v = array("d")
        self.peak = bytearray()  # 1 peak, 0 valley
        self.dropped = 0
        self.restart()

    def restart(self) -> None:
        """A new run of the test: its first extreme is not a turning point of the last run."""
        self._dir = 0
        self._hi = self._lo = math.nan
        self._hi_t = self._lo_t = math.nan

    def _emit(self, t: float, v: float, peak: int) -> None:
        if len(self.t) >= self.limit:
            self.dropped += 1
            return
        self.t.append(t)
        self.v.append(v)
        self.peak.append(peak)

    def feed(self, ts: Iterable[float], vs: Iterable[float]) -> None:
        h = self.h
        d, hi, lo, hi_t, lo_t = self._dir, self._hi, self._lo, self._hi_t, self._lo_t
        for t, v in zip(ts, vs, strict=True):
            if d > 0:
                if v > hi:
                    hi, hi_t = v, t
                elif hi - v >= h:
                    self._emit(hi_t, hi, 1)
                    d, lo, lo_t = -1, v, t
            elif d < 0:
                if v < lo:
                    lo, lo_t = v, t
                elif v - lo >= h:
                    self._emit(lo_t, lo, 0)
                    d, hi, hi_t = 1, v, t
            else:
                if not v <= hi:
                    hi, hi_t = v, t
                if not v >= lo:
                    lo, lo_t = v, t
                if v - lo >= h:
                    d, hi, hi_t = 1, v, t
                elif hi - v >= h:
                    d, lo, lo_t = -1, v, t
        self._dir, self._hi, self._lo, self._hi_t, self._lo_t = d, hi, lo, hi_t, lo_t

    def arrays(self, peak: bool) -> tuple[np.ndarray, np.ndarray]:
        kind = np.frombuffer(bytes(self.peak), dtype=np.uint8).astype(bool)
        sel = kind if peak else ~kind
        return np.frombuffer(self.t, dtype=float)[sel], np.frombuffer(self.v, dtype=float)[sel]


@dataclass
class Cycles:
    """Per cycle of the reference (a reference peak and the valley after it): the reference's and the feedback's
    peak and valley [m], at the reference peak's time [s]; NaN where the feedback had no turning point of that
    kind within the reference's half-cycles around it."""

    t: np.ndarray
    ref_peak: np.ndarray
    fb_peak: np.ndarray
    ref_valley: np.ndarray
    fb_valley: np.ndarray

    @property
    def n(self) -> int:
        return len(self.t)


@dataclass
class Event:
    t: float
    cycle: int
    run: int
    what: str
    #: a fault latched at this event
    fault: bool = False


@dataclass
class ProgramEvent:
    """One row of a run's events table (a program's event that fired, or a detector's trip or clear), its time
    on the test's axis."""

    t: float
    cycle: int
    segment: int
    segment_cycle: int
    run: int
    source: str
    name: str
    condition: str
    action: str
    reason: str


@dataclass
class AcquiredPeaks:
    """The acquisition's peak/valley table over the test's runs: per measured cycle, the test's count, the segment,
    the feedback's peak and valley and the segment's targets (NaN: none) [m, or N in force control]."""

    cycle: np.ndarray
    segment: np.ndarray
    peak: np.ndarray
    valley: np.ndarray
    target_peak: np.ndarray
    target_valley: np.ndarray

    @property
    def n(self) -> int:
        return len(self.cycle)

    def errors_pct(self) -> tuple[np.ndarray, np.ndarray]:
        """Peak and valley errors in % of the target's half-range (NaN without targets)."""
        half = 0.5 * (self.target_peak - self.target_valley)
        with np.errstate(invalid="ignore", divide="ignore"):
            ok = half > 0
            pe = np.where(ok, (self.peak - self.target_peak) / np.where(ok, half, 1.0) * 100.0, np.nan)
            ve = np.where(ok, (self.valley - self.target_valley) / np.where(ok, half, 1.0) * 100.0, np.nan)
        return pe, ve


@dataclass
class Report:
    """What a report shows, computed from one test's runs."""

    runs: list[Run]
    rows: int
    duration_s: float
    boundaries: list[float]
    signals: dict[str, Decimated]
    error_abs_sum: float
    error_sq_sum: float
    error_max: float
    per_run: list[dict[str, float]]
    hysteresis: float
    cycles: Cycles
    turning_dropped: int
    events: list[Event]
    events_dropped: int
    events_recorded: bool
    programs: list[tuple[str, dict[str, object] | None, str]] = field(default_factory=list)
    #: the test the runs are (its id; "" for records written before tests were counted)
    test_id: str = ""
    #: the test's cycles done by its last run, and its program's; -1 where the records do not say
    test_cycles: int = -1
    programmed_cycles: int = -1
    #: per run: the test's count at its start and its end (-1 unknown)
    run_cycles: list[tuple[int, int]] = field(default_factory=list)
    #: what the runs controlled: "position" (y against yd, in m) or "force" (force against fd, in N)
    mode: str = "position"
    #: the runs' events tables (at most MAX_EVENTS rows kept; more counted), and whether any run has one
    program_events: list[ProgramEvent] = field(default_factory=list)
    program_events_dropped: int = 0
    program_events_recorded: bool = False
    #: the acquisition's peak/valley table over the runs that have one (None: no run has one)
    acquired: AcquiredPeaks | None = None

    @property
    def quantity(self) -> str:
        return QUANTITY[self.mode][0]

    @property
    def unit(self) -> str:
        """The unit the report shows the controlled quantity in (the signals are in it)."""
        return QUANTITY[self.mode][1]

    @property
    def scale(self) -> float:
        """The controlled quantity's SI value times this is it in :attr:`unit`."""
        return QUANTITY[self.mode][2]

    @property
    def decimated(self) -> bool:
        return self.rows > 2 * BUCKETS


# -- the runs ------------------------------------------------------------------------------------------------------


def _json_path(given: str) -> Path:
    if not isinstance(given, str) or not 0 < len(given) <= 4096 or "\x00" in given:
        raise RunRecordError("run: a path of 1 to 4096 characters, without NUL")
    p = Path(given)
    if p.suffix == ".json":
        return p
    for suffix in (".rows.parquet", ".parquet", ".toml"):
        if given.endswith(suffix):
            return Path(given[: -len(suffix)] + ".json")
    return Path(given + ".json")


def _text(doc: dict[str, Any], key: str, where: str) -> str:
    v = doc.get(key)
    if not isinstance(v, str):
        raise RunRecordError(f"{where}: key {key!r}: expected a string, got {type(v).__name__}")
    if len(v) > MAX_TEXT or "\x00" in v:
        raise RunRecordError(f"{where}: key {key!r}: a string of at most {MAX_TEXT} characters without NUL")
    return v


def _count(doc: dict[str, Any], key: str, where: str) -> int:
    v = doc.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise RunRecordError(f"{where}: key {key!r}: expected an integer, got {type(v).__name__}")
    if not 0 <= v <= 2**63 - 1:
        raise RunRecordError(f"{where}: key {key!r} = {v}: outside [0, 2**63 - 1]")
    return v


def _table_of_strings(v: Any, key: str, where: str) -> list[dict[str, str]]:
    """A list of flat tables (drive files, calibrations) as strings to show; anything nested is refused."""
    if not isinstance(v, list) or len(v) > MAX_LIST:
        raise RunRecordError(f"{where}: key {key!r}: expected a list of at most {MAX_LIST} tables")
    out = []
    for i, item in enumerate(v):
        if not isinstance(item, dict):
            raise RunRecordError(f"{where}: {key}[{i}]: expected a table, got {type(item).__name__}")
        row: dict[str, str] = {}
        for k, x in item.items():
            number = isinstance(x, int | float) and not isinstance(x, bool)
            if not (isinstance(x, str) or number) or (isinstance(x, float) and not math.isfinite(x)):
                raise RunRecordError(f"{where}: {key}[{i}].{k}: expected a string or a finite number")
            s = str(x) if not isinstance(x, int) or abs(x) < 10**18 else f"{float(x):.6g}"
            if len(k) > 200 or len(s) > MAX_TEXT:
                raise RunRecordError(f"{where}: {key}[{i}]: a key or value longer than {MAX_TEXT} characters")
            row[k] = s
        out.append(row)
    return out


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _file_of_run(directory: Path, stem: str, name: Any, where: str, index: int) -> Path:
    """``directory/name`` if ``name`` is one of this run's own file names; a name that would reach outside the
    run's directory, or another run's file, is refused (without looking at what it names)."""
    if not isinstance(name, str) or len(name) > 1024:
        raise RunRecordError(f"{where}: files[{index}]: expected a file name, got {type(name).__name__}")
    if "/" in name or "\\" in name or "\x00" in name or name in ("", ".", "..") or not name.startswith(stem):
        raise RunRecordError(
            f"{where}: files[{index}] = {name[:200]!r}: not a file of this run (a run's files lie beside its "
            f"JSON, named {stem}.<kind>): refused"
        )
    if not _FILE_OF_RUN.fullmatch(name[len(stem) :]):
        raise RunRecordError(f"{where}: files[{index}] = {name[:200]!r}: not a kind of file a run has: refused")
    return directory / name


def load_run(given: str) -> Run:
    """The run named by ``given`` (its JSON, or its stem), checked; :class:`RunRecordError` naming what is wrong."""
    path = _json_path(given)
    where = str(path)
    try:
        data = read_bounded(path, max_bytes=MAX_JSON_BYTES, what="run record (JSON)", nofollow=True)
    except InputFileError as err:
        msg = str(err)
        if "Too many levels of symbolic links" in msg:
            msg = f"{where}: is a symbolic link; a run record is read only as the regular file itself"
        raise RunRecordError(msg) from err
    try:
        doc = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as err:
        raise RunRecordError(f"{where}: not UTF-8 text (byte {err.start}): not a run record") from err
    except RecursionError as err:
        raise RunRecordError(f"{where}: nested too deeply: not a run record") from err
    except ValueError as err:  # JSONDecodeError, NaN/Infinity, an integer of thousands of digits
        raise RunRecordError(f"{where}: not a run record's JSON ({str(err)[:120]})") from err
    if not isinstance(doc, dict):
        raise RunRecordError(f"{where}: a run record is a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        shown = doc.get("format")
        shown = repr(shown[:40]) if isinstance(shown, str) else type(shown).__name__
        raise RunRecordError(f"{where}: key 'format' = {shown}: expected {FORMAT!r}")
    for key in _STRINGS:
        _text(doc, key, where)
    for key in ("program_sha256", "config_sha256"):
        if doc[key] and not _HEX64.fullmatch(doc[key]):
            raise RunRecordError(f"{where}: key {key!r}: expected 64 hexadecimal digits or empty")
    for key in _COUNTS:
        _count(doc, key, where)
    rate = doc.get("rate_hz")
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 1.0 <= rate <= 1e6:
        raise RunRecordError(f"{where}: key 'rate_hz': expected a number in [1, 1e6] Hz, got {rate!r:.40}")
    mode = doc.setdefault("mode", "position")  # a record written before force control is a position run
    if not isinstance(mode, str) or mode not in QUANTITY:
        shown = repr(mode[:40]) if isinstance(mode, str) else f"a {type(mode).__name__}"
        raise RunRecordError(f"{where}: key 'mode' = {shown}: expected one of {', '.join(QUANTITY)}")
    if doc["end_cycle"] + 1 < doc["start_cycle"]:
        raise RunRecordError(f"{where}: end_cycle {doc['end_cycle']} before start_cycle {doc['start_cycle']}")
    doc["test"], doc["counters"] = _test_and_counters(doc, where)
    doc["drive_files"] = _table_of_strings(doc.get("drive_files", []), "drive_files", where)
    calibrations = _table_of_strings(doc.get("calibrations", []), "calibrations", where)
    files = doc.get("files")
    if not isinstance(files, list) or len(files) > MAX_LIST:
        raise RunRecordError(f"{where}: key 'files': expected a list of at most {MAX_LIST} file names")
    directory = Path(os.path.realpath(path.parent))
    stem = path.name[: -len(".json")]
    named = [_file_of_run(directory, stem, f, where, i) for i, f in enumerate(files)]
    by_name = {p.name: p for p in named}
    recording = by_name.get(f"{stem}.parquet")
    if recording is None:
        raise RunRecordError(f"{where}: key 'files' does not list the run's recording {stem}.parquet")
    events = by_name.get(f"{stem}.events.parquet")
    peaks = by_name.get(f"{stem}.peaks.parquet")
    doc["events"] = _events_counts(doc, where) if events is not None else {"rows": 0, "dropped": 0}
    doc["acquisition_peaks"] = _acquired_peaks(doc, where) if peaks is not None else 0
    return Run(
        path, stem, doc, recording, by_name.get(f"{stem}.rows.parquet"), by_name.get(f"{stem}.toml"), calibrations,
        events, peaks,
    )


def _events_counts(doc: dict[str, Any], where: str) -> dict[str, int]:
    """The record's ``events`` (its events table's rows, and those not kept), checked."""
    ev = doc.get("events")
    if not isinstance(ev, dict):
        raise RunRecordError(f"{where}: key 'events': expected a table of rows and dropped (the events file is listed)")
    return {"rows": _count(ev, "rows", where + " events"), "dropped": _count(ev, "dropped", where + " events")}


def _acquired_peaks(doc: dict[str, Any], where: str) -> int:
    """The rows of the acquisition's peak/valley table the record says it wrote."""
    acq = doc.get("acquisition")
    rows = acq.get("rows") if isinstance(acq, dict) else None
    if not isinstance(rows, dict):
        raise RunRecordError(f"{where}: key 'acquisition.rows': expected a table (the peaks file is listed)")
    n = _count(rows, "peaks", where + " acquisition.rows")
    if n > MAX_TURNING:
        raise RunRecordError(f"{where}: key 'acquisition.rows.peaks' = {n}: above the bound of {MAX_TURNING} cycles")
    return n


def _test_and_counters(doc: dict[str, Any], where: str) -> tuple[dict[str, Any], dict[str, int]]:
    """The record's test (id, run) and cycle counts, checked; both empty for a record of before they were kept."""
    test, counters = doc.get("test"), doc.get("counters")
    if test is None and counters is None:
        return {}, {}
    if not isinstance(test, dict) or not isinstance(counters, dict):
        raise RunRecordError(f"{where}: keys 'test' and 'counters': expected two tables")
    tid = test.get("id")
    if not isinstance(tid, str) or not re.fullmatch(r"[0-9a-f]{32}", tid):
        raise RunRecordError(f"{where}: key 'test.id': expected 32 hexadecimal digits")
    out_test = {"id": tid, "run": _count(test, "run", where + " test"), "start_m": test.get("start_m")}
    start = out_test["start_m"]
    if start is not None and (isinstance(start, bool) or not isinstance(start, int | float) or abs(start) > 10.0):
        raise RunRecordError(f"{where}: key 'test.start_m': a position in [-10, 10] m or null")
    out_counts = {}
    for key in ("cycles_start", "total_cycles", "programmed_cycles", "piece", "segment"):
        if key in counters:
            out_counts[key] = _count(counters, key, where + " counters")
    return out_test, out_counts


def load_runs(given: list[str]) -> list[Run]:
    """The runs of one test, in the order given: one rig, one program, each started after the one before."""
    if not given:
        raise RunRecordError("run: at least one run record")
    if len(given) > MAX_RUNS:
        raise RunRecordError(f"run: {len(given)} runs, at most {MAX_RUNS} in one report")
    runs = [load_run(g) for g in given]
    first = runs[0]
    for r in runs[1:]:
        for key in ("rig", "program", "program_sha256"):
            if r.doc[key] != first.doc[key]:
                raise RunRecordError(
                    f"{r.json_path}: {key} {r.doc[key][:80]!r} is not the first run's {first.doc[key][:80]!r}: "
                    "the runs of one report are one test (one rig, one program)"
                )
    ids = {r.doc["test"].get("id", "") for r in runs}
    if len(ids) > 1:
        raise RunRecordError(
            f"run: the runs are of {len(ids)} tests ({', '.join(sorted(i[:8] for i in ids if i))}...): the runs of "
            "one report are one test (its record's test.id)"
        )
    for a, b in zip(runs, runs[1:], strict=False):
        if b.doc["start_utc"] < a.doc["start_utc"]:
            raise RunRecordError(f"{b.json_path}: started before {a.json_path}: give the runs in the order they ran")
    if len({r.json_path.resolve() for r in runs}) != len(runs):
        raise RunRecordError("run: the same run given twice")
    return runs


# -- reading a run's Parquet files, bounded --------------------------------------------------------------------


def _open_regular(path: Path, what: str) -> BinaryIO:
    """``path`` opened read-only without following a symbolic link, checked a regular file on the descriptor."""
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC | os.O_NOFOLLOW
    try:
        fd = os.open(path, flags)
    except FileNotFoundError as err:
        raise RunRecordError(f"{path}: the run's {what} is missing (listed in its JSON)") from err
    except OSError as err:
        if os.path.islink(path):
            raise RunRecordError(f"{path}: the run's {what} is a symbolic link: refused") from err
        raise RunRecordError(f"{path}: the run's {what} cannot be read: {err.strerror}") from err
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise RunRecordError(f"{path}: the run's {what} is not a regular file")
    return os.fdopen(fd, "rb")


class _Parquet:
    """A run's Parquet file, its columns checked against ``columns`` (all numeric), read in batches."""

    def __init__(self, path: Path, what: str, columns: tuple[str, ...], expected_rows: int) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.path, self.what, self.columns = path, what, columns
        self._file = _open_regular(path, what)
        try:
            # pre_buffer off: with it pyarrow 26 keeps every row group's bytes read so far until the file is closed
            # (memory grew with the run, 50 MB per 4 million rows of two columns)
            self.pf = pq.ParquetFile(self._file, pre_buffer=False)
            meta = self.pf.metadata
            names = set(self.pf.schema_arrow.names)
            missing = [c for c in columns if c not in names]
            if missing:
                raise RunRecordError(f"{path}: the run's {what} has no column {', '.join(missing)}")
            for c in columns:
                t = self.pf.schema_arrow.field(c).type
                if not (pa.types.is_floating(t) or pa.types.is_integer(t)):
                    raise RunRecordError(f"{path}: column {c} is {t}, expected numbers")
            big = max((meta.row_group(i).num_rows for i in range(meta.num_row_groups)), default=0)
            if big > MAX_GROUP_ROWS:
                raise RunRecordError(f"{path}: a row group of {big} rows, above the bound {MAX_GROUP_ROWS}")
            self.rows = meta.num_rows
        except RunRecordError:
            self._file.close()
            raise
        except (OSError, ValueError, pa.ArrowException) as err:
            self._file.close()
            why = type(err).__name__
            raise RunRecordError(f"{path}: the run's {what} is not a readable Parquet file ({why})") from err
        if self.rows != expected_rows:
            self._file.close()
            raise RunRecordError(
                f"{path}: {self.rows} rows, but the run's JSON says {expected_rows}: a truncated or replaced file"
            )

    def batches(self) -> Any:
        import pyarrow as pa

        try:
            for batch in self.pf.iter_batches(batch_size=BATCH_ROWS, columns=list(self.columns)):
                yield {c: batch.column(c).to_numpy(zero_copy_only=False) for c in self.columns}
        except (OSError, ValueError, pa.ArrowException) as err:
            why = type(err).__name__
            raise RunRecordError(f"{self.path}: the run's {self.what} cannot be read to its end ({why})") from err
        finally:
            self._file.close()

    def close(self) -> None:
        self._file.close()


def _checked(
    path: Path, cols: dict[str, np.ndarray], first_row: int, bounds: dict[str, float] = PLAUSIBLE
) -> dict[str, np.ndarray]:
    out = {}
    for name, values in cols.items():
        v = np.asarray(values, dtype=float)
        bad = np.flatnonzero(~(np.abs(v) <= bounds[name]))
        if bad.size:
            k = int(bad[0])
            raise RunRecordError(
                f"{path}: column {name}, row {first_row + k}: {float(v[k])!r} is not a finite value within "
                f"+-{PLAUSIBLE[name]:g} (a recorded run holds none such)"
            )
        out[name] = v
    return out


# -- the analysis --------------------------------------------------------------------------------------------------


def _mode_of(runs: list[Run]) -> str:
    modes = {r.doc["mode"] for r in runs}
    if len(modes) > 1:
        raise RunRecordError(f"{runs[0].json_path}: the runs are of both {' and '.join(sorted(modes))} control: one "
                             "report is of one controlled quantity")  # fmt: skip
    return modes.pop()


def _source(r: Run, mode: str) -> _Parquet:
    """The run's controlled rows: the recording (position), or the telemetry rows (force)."""
    if mode == "force":
        if r.rows is None:
            raise RunRecordError(f"{r.json_path}: a force run's report reads its telemetry rows: none recorded")
        return _Parquet(r.rows, "telemetry rows", tuple(c for c, _, _ in FORCE_COLUMNS), r.doc["rows"])
    return _Parquet(r.recording, "recording", tuple(PLAUSIBLE), r.doc["controlled_rows"])


def _controlled(r: Run, mode: str) -> Any:
    """The run's controlled rows in batches, checked, by the recording's names (``y_m``/``yd_m`` the feedback and
    reference: in a force run the force and fd [N]); a count that is not the JSON's is a replaced file."""
    if mode != "force":
        n = 0
        path = r.recording
        for raw in _source(r, mode).batches():
            yield _checked(path, raw, n)
            n += len(raw["t_s"])
        return
    path = r.rows
    assert path is not None
    bounds = {name: bound for _, name, bound in FORCE_COLUMNS}
    n = kept = 0
    for raw in _source(r, mode).batches():
        fd = np.asarray(raw["fd"], dtype=float)
        on = np.isfinite(fd)
        rows_on = np.flatnonzero(on)
        cols = {name: np.asarray(raw[c], dtype=float)[on] for c, name, _ in FORCE_COLUMNS}
        try:
            out = _checked(path, cols, 0, bounds)
        except RunRecordError:  # the row's number in the file, not in the selection
            for c, name, bound in FORCE_COLUMNS:
                bad = np.flatnonzero(~(np.abs(cols[name]) <= bound))
                if bad.size:
                    k = int(bad[0])
                    raise RunRecordError(
                        f"{path}: column {c}, row {n + int(rows_on[k])}: {float(cols[name][k])!r} is not a finite "
                        f"value within +-{bound:g} (a controlled row of a force run holds none such)"
                    ) from None
            raise
        n += fd.size
        kept += int(on.sum())
        yield out
    if kept != r.doc["controlled_rows"]:
        raise RunRecordError(
            f"{path}: {kept} rows in force control, but the run's JSON says {r.doc['controlled_rows']}: a replaced file"
        )


def _match(t_ref: np.ndarray, t_fb: np.ndarray, v_fb: np.ndarray, t_other: np.ndarray) -> np.ndarray:
    """For each reference turning point (at ``t_ref``), the feedback's turning point of the same kind nearest in
    time between the reference's turning points of the other kind (``t_other``) around it; NaN if none."""
    out = np.full(len(t_ref), np.nan)
    if not len(t_fb) or not len(t_ref):
        return out
    around = np.concatenate(([-np.inf], t_other, [np.inf]))
    j = np.searchsorted(t_other, t_ref)
    lo, hi = around[j], around[j + 1]  # the other kind's turning points before and after each reference one
    k = np.searchsorted(t_fb, t_ref)
    left, right = np.clip(k - 1, 0, len(t_fb) - 1), np.clip(k, 0, len(t_fb) - 1)
    k = np.where(np.abs(t_fb[left] - t_ref) <= np.abs(t_fb[right] - t_ref), left, right)
    ok = (t_fb[k] > lo) & (t_fb[k] < hi)
    out[ok] = v_fb[k[ok]]
    return out


def _floats(values: np.ndarray) -> memoryview:
    """A batch's column as Python floats made one at a time as :meth:`Turning.feed` reaches them (a view of the
    array, iterated), not a list of the batch's floats all at once: the same values, without a batch's worth of
    float objects allocated and freed per column."""
    return memoryview(np.ascontiguousarray(values, dtype=np.float64)).cast("B").cast("d")


def cycles_of(ref: Turning, fb: Turning) -> Cycles:
    """The per-cycle table: each reference peak with the reference valley after it, and the feedback's."""
    rp_t, rp_v = ref.arrays(True)
    rv_t, rv_v = ref.arrays(False)
    fp_t, fp_v = fb.arrays(True)
    fv_t, fv_v = fb.arrays(False)
    fb_peak = _match(rp_t, fp_t, fp_v, rv_t)
    fb_valley_all = _match(rv_t, fv_t, fv_v, rp_t)
    j = np.searchsorted(rv_t, rp_t, side="right")  # the valley after each peak
    has = j < len(rv_t)
    jj = np.minimum(j, max(len(rv_t) - 1, 0))
    ref_valley = np.where(has, rv_v[jj] if len(rv_v) else np.nan, np.nan)
    fb_valley = np.where(has, fb_valley_all[jj] if len(rv_v) else np.nan, np.nan)
    return Cycles(rp_t, rp_v, fb_peak, ref_valley, fb_valley)


def _state_name(code: int) -> str:
    try:
        return HildState(code).name
    except ValueError:
        return f"state {code}"


def _fault_name(code: int) -> str:
    try:
        return Fault(code).name
    except ValueError:
        return f"fault {code}"


def read_program(run: Run) -> tuple[dict[str, object] | None, str]:
    """The run's program table and its text (``None, ""`` when the run recorded no program file)."""
    if run.program is None:
        return None, ""
    try:
        data = read_bounded(run.program, max_bytes=MAX_PROGRAM_BYTES, what="program file", nofollow=True)
        return parse_toml(data, str(run.program)), data.decode("utf-8")
    except InputFileError as err:
        msg = str(err)
        if "Too many levels of symbolic links" in msg:
            msg = f"{run.program}: the run's program file is a symbolic link: refused"
        raise RunRecordError(msg) from err


def analyse(runs: list[Run], hysteresis: float | None = None, buckets: int = BUCKETS) -> Report:
    """Stream the runs' recordings once for the plots, the error and the range, once more for the turning points
    (their hysteresis is ``hysteresis`` [m, or N in force control], default :data:`HYSTERESIS_SHARE` of the
    reference's range), and their telemetry rows for the events. A run in force control (its JSON's ``mode``) is
    read from its telemetry rows, the force against fd; one of position control from its recording."""
    programs = [(r.stem, *read_program(r)) for r in runs]
    mode = _mode_of(runs)
    scale = QUANTITY[mode][2]
    opened = []
    try:
        for r in runs:
            opened.append(_source(r, mode))
    except RunRecordError:
        for p in opened:
            p.close()
        raise
    total = sum(p.rows for p in opened) if mode != "force" else sum(r.doc["controlled_rows"] for r in runs)
    for p in opened:
        p.close()
    if total == 0:
        raise RunRecordError(f"{runs[0].json_path}: the run recorded no controlled rows: nothing to report")
    if total > MAX_ROWS:
        raise RunRecordError(f"run: {total} rows, above the bound of {MAX_ROWS} rows in one report")
    signals = {k: Decimated.empty(min(buckets, total)) for k in ("y", "yd", "e", "u", "p1", "p2")}
    abs_sum = sq_sum = 0.0
    e_max = 0.0
    per_run: list[dict[str, float]] = []
    offsets: list[tuple[float, float]] = []  # per run: its first t, its offset on the test's axis
    boundaries: list[float] = []
    ref_lo, ref_hi = math.inf, -math.inf
    index = 0
    offset = 0.0
    for r in runs:
        t0 = t_last = math.nan
        r_abs = r_sq = r_max = 0.0
        n = 0
        for c in _controlled(r, mode):
            t = c["t_s"]
            if index + t.size > total:
                raise RunRecordError(f"{r.json_path}: more controlled rows than its JSON says: a replaced file")
            if not t.size:
                continue
            if math.isnan(t0):
                t0 = float(t[0])
            if np.any(np.diff(t) < 0) or (not math.isnan(t_last) and t[0] < t_last):
                raise RunRecordError(f"{r.recording}: column t_s goes back in time near row {n}: not a recording")
            t_last = float(t[-1])
            x = offset + (t - t0)
            e = c["y_m"] - c["yd_m"]
            idx = np.arange(index, index + t.size)
            for key, col, f in (
                ("y", "y_m", scale), ("yd", "yd_m", scale), ("u", "u_V", 1.0), ("p1", "p1_Pa", 1e-6),
                ("p2", "p2_Pa", 1e-6),
            ):  # fmt: skip
                signals[key].add(idx, x, c[col] * f, total)
            signals["e"].add(idx, x, e * scale, total)
            ae = np.abs(e)
            r_abs += float(ae.sum())
            r_sq += float(np.dot(e, e))
            r_max = max(r_max, float(ae.max()))
            ref_lo = min(ref_lo, float(c["yd_m"].min()))
            ref_hi = max(ref_hi, float(c["yd_m"].max()))
            index += t.size
            n += t.size
        per_run.append(
            {"rows": n, "duration": (t_last - t0) if n else 0.0, "mean": r_abs / max(n, 1), "max": r_max,
             "rms": math.sqrt(r_sq / max(n, 1))}
        )  # fmt: skip
        abs_sum, sq_sum, e_max = abs_sum + r_abs, sq_sum + r_sq, max(e_max, r_max)
        offsets.append((t0, offset))
        if n:
            dt = 1.0 / float(r.doc["rate_hz"])
            offset += (t_last - t0) + dt
        boundaries.append(offset)
    least = MIN_FORCE_HYSTERESIS if mode == "force" else MIN_HYSTERESIS
    h = hysteresis if hysteresis is not None else max(least, HYSTERESIS_SHARE * (ref_hi - ref_lo))
    ref, fb = Turning(h), Turning(h)
    for r, (t0, off) in zip(runs, offsets, strict=True):
        ref.restart()
        fb.restart()
        for raw in _controlled(r, mode):
            x = _floats(off + (np.asarray(raw["t_s"], dtype=float) - t0))
            ref.feed(x, _floats(raw["yd_m"]))
            fb.feed(x, _floats(raw["y_m"]))
    events, dropped, recorded = _events(runs, offsets, [pr["duration"] for pr in per_run])
    program_events, program_dropped = _program_events(runs, offsets)
    return Report(
        runs=runs,
        rows=total,
        duration_s=boundaries[-1] if boundaries else 0.0,
        boundaries=boundaries[:-1],
        signals=signals,
        error_abs_sum=abs_sum,
        error_sq_sum=sq_sum,
        error_max=e_max,
        per_run=per_run,
        hysteresis=h,
        cycles=cycles_of(ref, fb),
        turning_dropped=ref.dropped + fb.dropped,
        events=events,
        events_dropped=dropped,
        events_recorded=recorded,
        programs=programs,
        mode=mode,
        program_events=program_events,
        program_events_dropped=program_dropped,
        program_events_recorded=any(r.events is not None for r in runs),
        acquired=_acquired(runs, mode),
        **_test_counts(runs),
    )


def _test_counts(runs: list[Run]) -> dict[str, Any]:
    """The test's id and counts from its runs' records (the last run's end is the test's count)."""
    counts = [r.doc["counters"] for r in runs]
    return {
        "test_id": runs[0].doc["test"].get("id", ""),
        "test_cycles": max((c.get("total_cycles", -1) for c in counts), default=-1),
        "programmed_cycles": counts[-1].get("programmed_cycles", -1),
        "run_cycles": [(c.get("cycles_start", -1), c.get("total_cycles", -1)) for c in counts],
    }


def _events(
    runs: list[Run], offsets: list[tuple[float, float]], durations: list[float]
) -> tuple[list[Event], int, bool]:
    """The state and fault changes in the runs' telemetry rows (each run's first row's state as its start)."""
    events: list[Event] = []
    dropped = 0
    recorded = False
    for k, (r, (t0, off)) in enumerate(zip(runs, offsets, strict=True)):
        if r.rows is None:
            continue
        recorded = True
        state = fault = -1
        for raw in _Parquet(r.rows, "telemetry rows", EVENT_COLUMNS, r.doc["rows"]).batches():
            st = np.asarray(raw["state"], dtype=np.int64)
            fa = np.asarray(raw["fault"], dtype=np.int64)
            t = np.asarray(raw["t"], dtype=float)
            cyc = np.asarray(raw["cycle"], dtype=np.int64)
            if not np.all(np.isfinite(t)) or not np.all(np.abs(t) <= PLAUSIBLE["t_s"]):
                raise RunRecordError(f"{r.rows}: column t holds a value that is not a finite time")
            prev_st = np.concatenate(([state], st[:-1]))
            prev_fa = np.concatenate(([fault], fa[:-1]))
            for i in np.flatnonzero((st != prev_st) | (fa != prev_fa)).tolist():
                before_st = int(prev_st[i])
                before_fa = int(prev_fa[i])
                parts = []
                if int(st[i]) != before_st:
                    now = _state_name(int(st[i]))
                    parts.append(f"{_state_name(before_st)} -> {now}" if before_st >= 0 else f"run starts in {now}")
                if int(fa[i]) != before_fa and (before_fa >= 0 or int(fa[i]) != 0):
                    parts.append(f"fault {_fault_name(int(fa[i]))}" if int(fa[i]) else "fault cleared")
                if not parts:
                    continue
                x = off + (float(t[i]) - t0) if not math.isnan(t0) else off  # a run of no controlled row: no time
                if len(events) < MAX_EVENTS:
                    latched = int(fa[i]) != 0 and int(fa[i]) != before_fa
                    events.append(Event(x, int(cyc[i]), k, "; ".join(parts), latched))
                else:
                    dropped += 1
            if st.size:
                state, fault = int(st[-1]), int(fa[-1])
        x_end = off + durations[k]
        if len(events) < MAX_EVENTS:
            events.append(Event(x_end, r.doc["end_cycle"], k, f"run ends: {r.doc['outcome']} ({r.doc['reason']})"))
        else:
            dropped += 1
    return events, dropped, recorded


#: The events table's columns a report reads: numbers, then strings (:data:`hild.app.runrecord.EVENT_COLUMNS`).
EVENT_NUMBERS = ("t", "cycle", "segment", "segment_cycle")
EVENT_STRINGS = ("source", "name", "condition", "action", "reason")
#: The peak/valley table's columns a report reads; the targets are left NaN in a table written before them.
PEAK_COLUMNS = ("cycle", "segment", "peak", "valley")
TARGET_COLUMNS = ("target_peak", "target_valley")


def _open_table(path: Path, what: str, expected_rows: int) -> tuple[Any, Any]:
    """``(file, ParquetFile)`` of a run's table, its row groups and rows checked (the caller closes the file)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    f = _open_regular(path, what)
    try:
        pf = pq.ParquetFile(f, pre_buffer=False)
        meta = pf.metadata
        big = max((meta.row_group(i).num_rows for i in range(meta.num_row_groups)), default=0)
        if big > MAX_GROUP_ROWS:
            raise RunRecordError(f"{path}: a row group of {big} rows, above the bound {MAX_GROUP_ROWS}")
        if meta.num_rows != expected_rows:
            raise RunRecordError(
                f"{path}: {meta.num_rows} rows, but the run's JSON says {expected_rows}: a truncated or replaced file"
            )
    except RunRecordError:
        f.close()
        raise
    except (OSError, ValueError, pa.ArrowException) as err:
        f.close()
        raise RunRecordError(f"{path}: the run's {what} is not a readable Parquet file ({type(err).__name__})") from err
    return f, pf


def _column_kinds(pf: Any, path: Path, numbers: tuple[str, ...], strings: tuple[str, ...] = ()) -> None:
    import pyarrow as pa

    schema = pf.schema_arrow
    for c in (*numbers, *strings):
        if c not in schema.names:
            raise RunRecordError(f"{path}: no column {c}")
        t = schema.field(c).type
        ok = pa.types.is_string(t) or pa.types.is_large_string(t) if c in strings else (
            pa.types.is_floating(t) or pa.types.is_integer(t)
        )
        if not ok:
            raise RunRecordError(f"{path}: column {c} is {t}, expected {'text' if c in strings else 'numbers'}")


def _program_events(runs: list[Run], offsets: list[tuple[float, float]]) -> tuple[list[ProgramEvent], int]:
    """The rows of the runs' events tables (at most :data:`MAX_EVENTS` kept), each value checked, on the test's
    time axis."""
    import pyarrow as pa

    out: list[ProgramEvent] = []
    dropped = 0
    for k, (r, (t0, off)) in enumerate(zip(runs, offsets, strict=True)):
        dropped += r.doc["events"]["dropped"]
        if r.events is None:
            continue
        path = r.events
        f, pf = _open_table(path, "events table", r.doc["events"]["rows"])
        n = 0
        try:
            _column_kinds(pf, path, EVENT_NUMBERS, EVENT_STRINGS)
            for batch in pf.iter_batches(batch_size=BATCH_ROWS, columns=[*EVENT_NUMBERS, *EVENT_STRINGS]):
                nums = {c: batch.column(c).to_numpy(zero_copy_only=False).astype(float) for c in EVENT_NUMBERS}
                for c, v in nums.items():
                    bound = PLAUSIBLE["t_s"] if c == "t" else 2.0**63
                    bad = np.flatnonzero(~(np.abs(v) <= bound) | ((v < 0) if c != "t" else False))
                    if bad.size:
                        raise RunRecordError(f"{path}: column {c}, row {n + int(bad[0])}: not a finite value in range")
                texts = {c: batch.column(c).to_pylist() for c in EVENT_STRINGS}
                for c, v in texts.items():
                    for i, x in enumerate(v):
                        if not isinstance(x, str) or len(x) > MAX_TEXT or "\x00" in x:
                            raise RunRecordError(
                                f"{path}: column {c}, row {n + i}: a string of at most {MAX_TEXT} characters "
                                "without NUL expected"
                            )
                for i in range(batch.num_rows):
                    if len(out) >= MAX_EVENTS:
                        dropped += batch.num_rows - i
                        break
                    t = float(nums["t"][i])
                    out.append(ProgramEvent(
                        off + (t - t0) if not math.isnan(t0) else off, int(nums["cycle"][i]), int(nums["segment"][i]),
                        int(nums["segment_cycle"][i]), k, *(texts[c][i] for c in EVENT_STRINGS),
                    ))  # fmt: skip
                n += batch.num_rows
        except RunRecordError:
            raise  # a ValueError too: said as it is
        except (OSError, ValueError, pa.ArrowException) as err:
            raise RunRecordError(f"{path}: the run's events table cannot be read ({type(err).__name__})") from err
        finally:
            f.close()
    return out, dropped


def _acquired(runs: list[Run], mode: str) -> AcquiredPeaks | None:
    """The acquisition's peak/valley tables of the runs that have one, joined in run order; every value checked
    (a peak and a valley finite within the plausible range of the controlled quantity, a target that or NaN)."""
    import pyarrow as pa

    bound = 1e7 if mode == "force" else PLAUSIBLE["y_m"]
    parts: dict[str, list[np.ndarray]] = {c: [] for c in (*PEAK_COLUMNS, *TARGET_COLUMNS)}
    have = False
    for r in runs:
        if r.peaks is None:
            continue
        have = True
        path = r.peaks
        f, pf = _open_table(path, "peak/valley table", r.doc["acquisition_peaks"])
        try:
            _column_kinds(pf, path, PEAK_COLUMNS)
            targets = all(c in pf.schema_arrow.names for c in TARGET_COLUMNS)
            if targets:
                _column_kinds(pf, path, TARGET_COLUMNS)
            cols = [*PEAK_COLUMNS, *(TARGET_COLUMNS if targets else ())]
            n = 0
            for batch in pf.iter_batches(batch_size=BATCH_ROWS, columns=cols):
                got = {c: batch.column(c).to_numpy(zero_copy_only=False).astype(float) for c in cols}
                for c in cols:
                    v = got[c]
                    limit = 2.0**63 if c in ("cycle", "segment") else bound
                    ok = np.abs(v) <= limit
                    if c in TARGET_COLUMNS:
                        ok |= np.isnan(v)
                    if c in ("cycle", "segment"):
                        ok &= v >= 0
                    bad = np.flatnonzero(~ok)
                    if bad.size:
                        raise RunRecordError(
                            f"{path}: column {c}, row {n + int(bad[0])}: {float(v[bad[0]])!r} is not a finite value "
                            f"within +-{limit:g}"
                        )
                    parts[c].append(v)
                if not targets:
                    for c in TARGET_COLUMNS:
                        parts[c].append(np.full(batch.num_rows, np.nan))
                n += batch.num_rows
        except RunRecordError:
            raise  # a ValueError too: said as it is
        except (OSError, ValueError, pa.ArrowException) as err:
            raise RunRecordError(f"{path}: the run's peak/valley table cannot be read ({type(err).__name__})") from err
        finally:
            f.close()
    if not have:
        return None
    joined = {c: np.concatenate(v) if v else np.zeros(0) for c, v in parts.items()}
    return AcquiredPeaks(
        joined["cycle"].astype(np.int64), joined["segment"].astype(np.int64), joined["peak"], joined["valley"],
        joined["target_peak"], joined["target_valley"],
    )
