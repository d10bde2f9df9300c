"""Every program run recorded: its rows as Parquet in the runs directory, the program file and digests beside.

A run is one program from the cycle the loop started it to the cycle it left ACTIVE (back home in READY, a
fault, a stop). For each, in ``[rig] runs_dir`` (``hild sim --runs DIR``)::

    <rig>-<program>-<UTC start, YYYYmmddTHHMMSSZ>.parquet       time, command, position, P1, P2, reference of the
                                                                controlled cycles: what `hild identify` reads
    <rig>-<program>-<UTC start>.rows.parquet                    every telemetry row of the run (all columns)
    <rig>-<program>-<UTC start>.toml                            the program file as it was checked (if from a file)
    <rig>-<program>-<UTC start>.drive<k>.csv                    each drive file it plays, if unchanged since checked
    <rig>-<program>-<UTC start>.json                            config and program sha256, start/end cycle, outcome,
                                                                the calibrations it ran with (serial, dates, scale,
                                                                offset, the run's zero), the test it belongs to
                                                                and its cycle counters
    <rig>-<program>-<UTC start>.events.parquet                  the run's events: each program event that fired
                                                                (its mark, hold, stop, end or jump), each
                                                                [[detectors]] trip and clear (:data:`EVENT_COLUMNS`)
    <rig>-<program>-<UTC start>.<table>.parquet                 what the program's [acquisition] asks for:
                                                                peaks, crossings, decimated, captures
                                                                (hild.app.acquisition), computed at the end in a
                                                                process of its own

The loop only tells :class:`RunRecorder` when a run opens and closes, and each event of the run (one tuple on a
queue each, on its rare path: :meth:`RunRecorder.event`; the queue's ``put`` never blocks). The events of a run are
kept on the recorder's thread (at most :data:`MAX_RUN_EVENTS`; more are counted as ``events.dropped`` in the JSON)
and written at its end as ``<stem>.events.parquet`` (always, with no row when nothing fired), before the
acquisition tables, whose captures may be triggered by them.
The recorder's thread copies the run's rows out of the telemetry ring while the run goes on (every
:data:`DRAIN_S`, so a run longer than the ring is kept whole) and writes the files after the run closed. The
ring is written by the loop's thread only; a copy here is one ``bytes`` of a slice (taken under the GIL) and is
checked against the ring's counter afterwards: rows the writer may have lapped meanwhile are dropped and
counted as ``rows_lost`` in the JSON, never written as if they were good.

Every run belongs to a test (``test``: its id, this run's number in it, the run it resumes, where the program
was compiled from): a program started afresh begins a test of its own; ``hild ctl resume-test RUN`` runs the rest
of RUN's test at its count (hild.app.resume), and its record carries the same test id. ``counters`` holds the
test's cycle counts at the run's start and end (total, programmed, per segment, the segment, block play and piece
the run ended in): what a resume goes on from and what ``hild report`` adds up.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import queue
import re
import stat
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hild import extras
from hild.app.acquisition import asks
from hild.daemon.config import DaemonConfig
from hild.daemon.operation import ProgramRun
from hild.errors import ConfigError
from hild.host.faultfile import replace_synced
from hild.model.program import MAX_DRIVE_BYTES
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.schema import ROW_SIZE, SCHEMA_VERSION, rows_to_array

if TYPE_CHECKING:
    import pyarrow as pa

log = logging.getLogger(__name__)

#: How often the recorder copies the rows of an open run out of the ring [s] (the ring holds >= 4 s at 1 kHz).
DRAIN_S = 0.25
FORMAT = "hild-run 1"
#: The longest the acquisition tables of one run may take to compute and write [s] (some 2 us a row).
ACQUISITION_TIMEOUT_S = 1800.0
_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")
#: Most events kept per run (a mark per cycle of a 10,000-cycle block fits); more are counted, not kept.
MAX_RUN_EVENTS = 100_000
#: Longest event string kept (a reason is some 150 characters) [characters].
MAX_EVENT_TEXT = 500
#: The events table's columns: ``t`` [s] and ``loop_cycle`` as the rows' ``t`` and ``cycle`` (the cycle whose
#: rare path took it), ``cycle`` the test's count (``cycle_count``), ``segment`` the program's top-level segment
#: (1 the first, 0 none), ``segment_cycle`` the watched segment's cycles counted (0 for a detector), ``source``
#: ``program`` or ``detector``, ``name`` (the event's or the detector's), ``condition`` (``peak_drift``...
#: ``input``; for a detector ``tripped`` or ``cleared``), ``action`` and ``reason``.
EVENT_COLUMNS = (
    "t", "loop_cycle", "cycle", "segment", "segment_cycle", "source", "name", "condition", "action", "reason",
)  # fmt: skip


def checked_runs_dir(cfg: DaemonConfig, directory: str | Path) -> Path:
    """The runs directory, made if missing and probed writable now (not at the end of a run):
    ``ConfigError`` naming the key and the reason otherwise."""
    p = Path(directory)
    extras.require("rig.runs_dir (run recording as Parquet)", "commission", ("pyarrow",))
    probe = p / f".probe-{os.getpid()}"
    try:
        p.mkdir(parents=True, exist_ok=True)
        try:
            probe.write_bytes(b"probe\n")
        finally:  # made but not written (a full disk): not left behind at each refused start
            with contextlib.suppress(FileNotFoundError):
                probe.unlink()
    except OSError as err:
        raise ConfigError(
            f"{cfg.source}: rig.runs_dir = {str(p)!r}: runs cannot be recorded there ({err.strerror or err})"
        ) from err
    return p


def run_name(rig: str, program: str, start_unix_s: float) -> str:
    """``<rig>-<program>-<UTC start>``, with anything but ``[A-Za-z0-9_-]`` in the program's name as ``_``."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(start_unix_s))
    return f"{rig}-{_UNSAFE.sub('_', program)[:64] or 'program'}-{stamp}"


class _OpenRun:
    def __init__(
        self, program: ProgramRun, cycle: int, unix_s: float, calibrations: tuple[dict[str, Any], ...] = ()
    ) -> None:
        self.program = program
        self.calibrations = calibrations
        self.start_cycle = cycle
        self.unix_s = unix_s
        self.next_seq = cycle  # ring sequence = cycle (one row per cycle from cycle 0)
        self.chunks: list[bytes] = []
        self.lost = 0
        self.events: list[tuple[Any, ...]] = []
        self.events_dropped = 0


class RunRecorder:
    """Records the program runs of one daemon into ``directory`` on a thread of its own (:meth:`close` ends it
    after writing what is still open or pending). ``opened``/``closed`` are the loop's calls. ``calibrations``
    gives the transducers' calibrations in force (:attr:`hild.daemon.transducers.Transducers.record`: an object
    replaced whole when a zero changes, so the reference taken at a run's start is what it ran with)."""

    def __init__(
        self,
        cfg: DaemonConfig,
        ring: TelemetryRing,
        directory: Path,
        calibrations: Callable[[], tuple[dict[str, object], ...]] = tuple,
    ) -> None:
        self.cfg = cfg
        self._calibrations = calibrations
        self.ring = ring
        self.directory = Path(directory)
        self.written: list[Path] = []
        self.failures = 0
        self._q: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
        self._reader = ring.reader()
        self._thread = threading.Thread(target=self._serve, name="hild-runs", daemon=True)
        self._thread.start()

    # -- the loop's side (rare path: one tuple on a queue) --------------------------------------------------
    def opened(self, program: ProgramRun, cycle: int) -> None:
        self._q.put(("open", program, cycle, time.time(), self._calibrations()))

    def closed(self, cycle: int, outcome: str, reason: str, counters: dict[str, object] | None = None) -> None:
        self._q.put(("close", cycle, outcome, reason, time.time(), dict(counters or {})))

    def event(self, record: tuple[Any, ...]) -> None:
        """One event of the open run, as :data:`EVENT_COLUMNS` (made on the rare path; kept on this thread)."""
        self._q.put(("event", record))

    # -- the recorder's thread ------------------------------------------------------------------------------
    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is pending (a run still open is written as ``outcome = "unfinished"``) and stop."""
        self._q.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("run recorder: still writing after %g s; its last run may be incomplete", timeout_s)

    def _serve(self) -> None:
        run: _OpenRun | None = None
        while True:
            try:
                msg = self._q.get(timeout=DRAIN_S)
            except queue.Empty:
                if run is not None:
                    self._drain(run, self.ring.written)
                continue
            if msg is None:
                if run is not None:
                    self._finish(run, self.ring.written - 1, "unfinished", "the daemon stopped", time.time(), {})
                return
            if msg[0] == "event":
                if run is not None:
                    if len(run.events) < MAX_RUN_EVENTS:
                        run.events.append(msg[1])
                    else:
                        run.events_dropped += 1
            elif msg[0] == "open":
                if run is not None:  # cannot happen (a start needs READY), but never lose the first
                    self._finish(run, msg[2] - 1, "unfinished", "another program started", msg[3], {})
                run = _OpenRun(*msg[1:])
            elif run is not None:
                self._finish(run, *msg[1:])
                run = None

    def _drain(self, run: _OpenRun, end: int) -> None:
        """Copy the rows ``[run.next_seq, end)`` out of the ring, dropping any the loop may have lapped."""
        r = self._reader
        r.seq = run.next_seq
        first, data, lost = r.take(max(0, end - run.next_seq))
        after = r.written()
        n = len(data) // ROW_SIZE
        # slots reused while (or before) we copied, and the one the loop may be writing now: it packs row
        # ``after`` into the slot of ``after - capacity`` before it counts it
        unsafe = max(0, after + 1 - self.ring.capacity - first)
        if unsafe:
            cut = min(unsafe, n)
            data = data[cut * ROW_SIZE :]
            lost += cut
        run.lost += lost
        if data:
            run.chunks.append(data)
        run.next_seq = first + n

    def _finish(
        self, run: _OpenRun, end_cycle: int, outcome: str, reason: str, end_unix_s: float, counters: dict[str, Any]
    ) -> None:
        self._drain(run, end_cycle + 1)
        try:
            self._write(run, end_cycle, outcome, reason, end_unix_s, counters)
        except Exception:  # a full disk must not take the daemon down: said loudly, counted
            self.failures += 1
            log.exception("run recorder: the run of %s could not be written to %s", run.program.name, self.directory)

    def _write(
        self, run: _OpenRun, end_cycle: int, outcome: str, reason: str, end_unix_s: float, counters: dict[str, Any]
    ) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from hild.commission.recording import Recording

        cfg, prog = self.cfg, run.program
        stem = run_name(cfg.rig.name, prog.name, run.unix_s)
        base = self.directory / stem
        for k in range(2, 100):  # two runs started within one second
            if not base.with_suffix(".json").exists():
                break
            base = self.directory / f"{stem}-{k}"
        rows = rows_to_array(b"".join(run.chunks))
        # the controlled rows: a position reference, or a force one (force control: yd is NaN, fd is the reference)
        controlled = rows[np.isfinite(rows["yd"]) | np.isfinite(rows["fd"])] if rows.size else rows
        meta = {"rig": cfg.rig.name, "program": prog.name, "config_sha256": cfg.digest}
        rec = Recording.from_rows(controlled, source=f"hild run {cfg.rig.name} {prog.name}", meta=meta)
        _atomic(base.with_suffix(".parquet"), rec.write_parquet)
        table = pa.table({name: rows[name] for name in rows.dtype.names or ()})
        _atomic(base.with_name(base.name + ".rows.parquet"), lambda p: pq.write_table(table, str(p)))
        files = [base.with_suffix(".parquet"), base.with_name(base.name + ".rows.parquet")]
        events_path = base.with_name(base.name + ".events.parquet")
        events = events_table(run.events)
        _atomic(events_path, lambda p: pq.write_table(events, str(p)))
        files.append(events_path)
        acquired: dict[str, Any] = {}
        if asks(prog.acquisition):  # the program's [acquisition]: its tables, from the rows (and events) just written
            acquired = _acquire(base, prog, events_path)
            files.extend(base.with_name(f"{base.name}.{name}.parquet") for name in acquired.get("rows", {}))
        if prog.file:
            _atomic(base.with_suffix(".toml"), lambda p: p.write_bytes(prog.file))
            files.append(base.with_suffix(".toml"))
        drives = []
        for k, (path, digest) in enumerate(prog.drives):  # each drive file beside, if unchanged since checked
            copy = base.with_name(f"{base.name}.drive{k}{Path(path).suffix}")
            got: list[str] = []
            try:
                _atomic(copy, lambda p, path=path, got=got: got.append(_copy_bounded(path, p, MAX_DRIVE_BYTES)))
            except ConfigError as err:
                why = str(err)
            else:
                why = "" if got == [digest] else "changed since it was checked"
            if why:
                copy.unlink(missing_ok=True)
            else:
                files.append(copy)
            drives.append({"source": path, "sha256": digest, "file": "" if why else copy.name, "not_copied": why})
        doc = {
            "format": FORMAT,
            "rig": cfg.rig.name,
            "program": prog.name,
            "program_source": prog.source,
            "program_sha256": hashlib.sha256(prog.file).hexdigest() if prog.file else "",
            "drive_files": drives,
            "config": cfg.source,
            "config_sha256": cfg.digest,
            "rate_hz": cfg.loop.rate,
            "start_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(run.unix_s)),
            "end_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(end_unix_s)),
            "start_cycle": run.start_cycle,
            "end_cycle": end_cycle,
            "rows": int(rows.size),
            "controlled_rows": int(controlled.size),
            "mode": prog.mode,
            "rows_lost": run.lost,
            "outcome": outcome,
            "reason": reason,
            "files": [f.name for f in files],
            "calibrations": [dict(c) for c in run.calibrations],
            "row_schema": SCHEMA_VERSION,
            "test": _test_of(prog),
            "counters": _counters_of(prog, counters, rows),
            "events": {"rows": events.num_rows, "dropped": run.events_dropped},
        }
        if acquired:
            doc["acquisition"] = {"settings": prog.acquisition.model_dump(mode="json"), **acquired}
        _atomic(base.with_suffix(".json"), lambda p: p.write_text(json.dumps(doc, indent=2) + "\n"))
        self.written.append(base.with_suffix(".json"))
        log.info("run %s recorded: %d rows, %s (%s)", base.name, rows.size, outcome, self.directory)


def events_table(records: list[tuple[Any, ...]]) -> pa.Table:
    """The run's events as a pyarrow table of :data:`EVENT_COLUMNS` (strings cut to :data:`MAX_EVENT_TEXT`)."""
    import pyarrow as pa

    cols = list(zip(*records, strict=True)) if records else [()] * len(EVENT_COLUMNS)
    types = (pa.float64(), pa.int64(), pa.int64(), pa.int32(), pa.int64()) + (pa.string(),) * 5
    arrays = {}
    for name, values, kind in zip(EVENT_COLUMNS, cols, types, strict=True):
        if kind == pa.string():
            values = [str(v)[:MAX_EVENT_TEXT] for v in values]
        arrays[name] = pa.array(list(values), type=kind)
    return pa.table(arrays, metadata={"format": "hild-events 1"})


def _test_of(prog: ProgramRun) -> dict[str, Any]:
    """The test the run belongs to: the one it resumes, or a new one it begins."""
    link = prog.test
    start = link.start_m if link is not None else prog.checked_from
    return {
        "id": link.test_id if link is not None else uuid.uuid4().hex,
        "run": link.run if link is not None else 1,
        "resumed_from": link.resumed_from if link is not None else "",
        "start_m": start if math.isfinite(start) else None,
    }


def _counters_of(prog: ProgramRun, counters: dict[str, Any], rows: np.ndarray) -> dict[str, Any]:
    """The test's counts at the run's start and end (the loop's, as the run closed; else the last row's)."""
    c = prog.reference.counts
    out: dict[str, Any] = {"cycles_start": c.before[0], "programmed_cycles": c.total}
    if counters:
        out.update({k: v for k, v in counters.items() if k not in ("test_id", "run")})
    elif rows.size:  # closed without the loop's word (the daemon stopped): the rows say where it got to
        out["total_cycles"] = int(rows["cycle_count"][-1])
    out.setdefault("total_cycles", c.before[0])
    return out


def targets_of(prog: ProgramRun) -> dict[str, list[float]]:
    """Each top-level segment's peak and valley targets (1 the first), where its sines have one pair: a watched
    sine's offset plus and minus its amplitude, a plain sine's extremes as compiled (a repeat block of sines of
    different targets, and a segment with no sine, have none)."""
    found: dict[int, set[tuple[float, float]]] = {}
    for p in getattr(prog.reference, "pieces", ()):
        spec = getattr(p, "cyclic", None)
        if spec is not None:
            pair = (spec.offset + spec.amplitude, spec.offset - spec.amplitude)
        elif str(getattr(p, "label", "")).endswith("(sine)") and getattr(p, "period", 0.0) > 0.0:  # not its approach
            pair = (float(p.high), float(p.low))
        else:
            continue
        if all(math.isfinite(v) for v in pair):
            found.setdefault(int(p.segment) + 1, set()).add(pair)
    return {str(seg): list(next(iter(pairs))) for seg, pairs in found.items() if len(pairs) == 1}


def _acquire(base: Path, prog: ProgramRun, events: Path | None = None) -> dict[str, Any]:
    """The program's acquisition tables written beside the run by a process of its own (:mod:`hild.app.acquisition`:
    Python per sample there, not beside the loop under this process's GIL), with the run's ``events`` table (what
    captures on a program event are triggered by) and the segments' targets (:func:`targets_of`);
    ``{"rows": {table: rows}}``, or ``{"error": why}`` if it failed (said loudly; the run's other files stand)."""
    rows = base.with_name(base.name + ".rows.parquet")
    extra = json.dumps({"events": str(events) if events is not None else "", "targets": targets_of(prog)})
    argv = [sys.executable, "-m", "hild.app.acquisition", str(rows), prog.acquisition.model_dump_json(), prog.mode,
            str(base), extra]  # fmt: skip
    try:
        proc = subprocess.run(argv, capture_output=True, timeout=ACQUISITION_TIMEOUT_S, check=False)
        if proc.returncode == 0:
            counts = json.loads(proc.stdout.decode("utf-8", "replace").strip().splitlines()[-1])
            return {"rows": {str(k): int(v) for k, v in counts.items()}}
        lines = proc.stderr.decode("utf-8", "replace").strip().splitlines()
        why = f"exit {proc.returncode}: {lines[-1][:300] if lines else ''}"
    except subprocess.TimeoutExpired:
        why = f"not done within {ACQUISITION_TIMEOUT_S:g} s"
    except (OSError, ValueError, IndexError) as err:
        why = f"{type(err).__name__}: {str(err)[:200]}"
    log.error("run recorder: the acquisition tables of %s were not written (%s)", base.name, why)
    return {"error": why}


def _atomic(path: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)``, fsynced, then renamed onto ``path`` and the directory fsynced: a reader never sees half a
    file, and a power cut leaves the whole file or none (never an empty record, or one naming empty files)."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        replace_synced(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _copy_bounded(path: str | os.PathLike[str], dest: str | os.PathLike[str], max_bytes: int) -> str:
    """Copy the regular file ``path`` (at most ``max_bytes``) to ``dest`` a megabyte at a time, the GIL released
    in every read, write and hash of a chunk; returns the sha256 of what was copied. :class:`ConfigError` as
    :func:`read_bounded` otherwise (``dest`` then may hold part of the file: the caller removes it)."""
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as err:
        raise ConfigError(f"{path}: cannot be opened: {err.strerror or type(err).__name__}") from err
    digest = hashlib.sha256()
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > max_bytes:
            raise ConfigError(f"{path}: not a regular file of at most {max_bytes} bytes")
        got = 0
        with open(dest, "wb") as out:
            while chunk := os.read(fd, 1 << 20):
                got += len(chunk)
                if got > max_bytes:
                    raise ConfigError(f"{path}: grew past the bound of {max_bytes} bytes while it was copied")
                digest.update(chunk)
                out.write(chunk)
    except OSError as err:
        raise ConfigError(f"{path}: cannot be copied: {err.strerror or type(err).__name__}") from err
    finally:
        os.close(fd)
    return digest.hexdigest()
