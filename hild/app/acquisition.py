"""A run's acquisition: the tables a program's ``[acquisition]`` asks for, computed from the run's rows after
the run ended, in a process of its own (``python -m hild.app.acquisition ROWS SETTINGS MODE BASE [EXTRA]``, EXTRA a
JSON object of the run's events table's path and each segment's targets, which the run
recorder's thread starts and waits for): never on the loop's thread, and never holding the daemon's GIL (a pass of
Python per sample beside the loop would keep it from the loop for milliseconds at a time).

Each is a dict of equal-length numpy columns (:func:`tables`), written by :mod:`hild.app.runrecord` beside the
run as ``<stem>.<name>.parquet``:

``peaks``       one row per measured cycle of the controlled quantity (``y`` [m] in position control, ``force``
                [N] in force control), by :class:`hild.model.peakvalley.PeakValleyDetector` per segment, its band
                ``hysteresis`` times the half-range of the segment's reference (a segment whose reference does not
                move has no cycles): ``cycle`` (the test's ``cycle_count`` at the valley), ``segment``, ``peak``,
                ``t_peak``, ``valley``, ``t_valley``, and the segment's ``target_peak`` and ``target_valley``
                (the program's: a sine's offset plus and minus its amplitude; NaN where the segment has none)
``crossings``   each crossing of each level by the measured position, counted once the position went
                ``crossing_hysteresis`` past the level (noise around it is one crossing): ``t`` (interpolated),
                ``cycle``, ``segment``, ``level``, ``direction`` (``up`` | ``down``)
``decimated``   every ``decimate``-th row, every column
``captures``    the rows within ``[-pre, +post]`` s of each trigger, every column, with ``capture`` (its number),
                ``trigger_cycle`` (the loop cycle of the trigger) and ``trigger`` (``fault``, ``segment N``, ``end``
                or ``event NAME``). The trigger ``fault`` is the first row whose ``fault`` is set; ``on = "event"``
                without ``event`` is each row where the program's ``segment`` changes (a jump, an end, a
                segment's natural end); with ``event = "NAME"`` it is the row of each of the run's program
                events (the run's events table, :data:`hild.app.runrecord.EVENT_COLUMNS`) whose name or
                condition is NAME, at the loop cycle whose rare path took it.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hild.host.faultfile import replace_synced
from hild.model.peakvalley import PeakValleyDetector
from hild.model.segments import MAX_CAPTURES, Acquisition
from hild.telemetry.schema import DTYPE

#: A parabola through 2 FIT + 1 samples refines each turning point (noise on the extreme).
FIT = 10
#: The peak/valley pass is Python per sample (about 1 us each), a chunk of this many samples at a time (a long run's
#: rows are never one Python list).
CHUNK = 500
#: A reference that moves less than this in a segment has no cycles there [m, or N in force control].
MIN_SWING = 1e-9
#: Segments' targets taken (a program has at most MAX_SEGMENTS top-level segments).
MAX_TARGETS = 1000


def tables(
    rows: np.ndarray,
    acq: Acquisition,
    mode: str = "position",
    events: list[tuple[int, str, str]] | None = None,
    targets: dict[int, tuple[float, float]] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """The tables ``acq`` asks for, by name, from the run's ``rows`` (:data:`hild.telemetry.schema.DTYPE`);
    ``events``: the run's program events as (loop cycle, name, condition); ``targets``: each segment's (peak,
    valley) targets."""
    out: dict[str, dict[str, np.ndarray]] = {}
    if acq.peak_valley:
        out["peaks"] = peaks(rows, acq.hysteresis, mode, targets)
    if acq.level_crossings:
        out["crossings"] = crossings(rows, acq.level_crossings, acq.crossing_hysteresis)
    if acq.decimate is not None:
        out["decimated"] = _columns(rows[:: acq.decimate])
    if acq.captures is not None:
        c = acq.captures
        out["captures"] = captures(rows, c.on, c.pre, c.post, c.event, events or [])
    return out


def _columns(rows: np.ndarray) -> dict[str, np.ndarray]:
    return {name: np.ascontiguousarray(rows[name]) for name in rows.dtype.names or ()}


def _blocks(segment: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` of each run of equal, non-zero ``segment`` values."""
    if segment.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(segment.astype(np.int64))) + 1
    edges = [0, *cuts.tolist(), int(segment.size)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if segment[a] != 0]


def peaks(
    rows: np.ndarray, hysteresis: float, mode: str = "position", targets: dict[int, tuple[float, float]] | None = None
) -> dict[str, np.ndarray]:
    """Each cycle's peak and valley of the controlled quantity, segment by segment, with its segment's targets."""
    measured, reference = ("force", "fd") if mode == "force" else ("y", "yd")
    cols: dict[str, list[float]] = {k: [] for k in ("cycle", "segment", "peak", "t_peak", "valley", "t_valley")}
    for a, b in _blocks(rows["segment"]):
        ref = rows[reference][a:b].astype(np.float64)
        ref = ref[np.isfinite(ref)]
        if ref.size == 0:
            continue
        half = 0.5 * float(ref.max() - ref.min())
        if not half > MIN_SWING:
            continue
        det = PeakValleyDetector(hysteresis * half, fit=FIT)
        seg = int(rows["segment"][a])
        for c in range(a, b, CHUNK):
            d = min(b, c + CHUNK)
            t = rows["t"][c:d].tolist()
            x = rows[measured][c:d].astype(np.float64)  # NaN, +-inf: not a sample (the detector skips them)
            count = rows["cycle_count"][c:d].tolist()
            for i, (ti, xi) in enumerate(zip(t, x.tolist(), strict=True)):
                if det.update(ti, xi):
                    cols["cycle"].append(count[i])
                    cols["segment"].append(seg)
                    cols["peak"].append(det.peak)
                    cols["t_peak"].append(det.t_peak)
                    cols["valley"].append(det.valley)
                    cols["t_valley"].append(det.t_valley)
    segment = np.asarray(cols["segment"], dtype=np.uint16)
    aims = targets or {}
    nan = (math.nan, math.nan)
    return {
        "cycle": np.asarray(cols["cycle"], dtype=np.uint64),
        "segment": segment,
        **{k: np.asarray(cols[k], dtype=np.float64) for k in ("peak", "t_peak", "valley", "t_valley")},
        "target_peak": np.asarray([aims.get(int(s), nan)[0] for s in segment.tolist()], dtype=np.float64),
        "target_valley": np.asarray([aims.get(int(s), nan)[1] for s in segment.tolist()], dtype=np.float64),
    }


def crossings(rows: np.ndarray, levels: list[float], band: float) -> dict[str, np.ndarray]:
    """Each crossing of each of ``levels`` by the measured position, with a hysteresis of ``band`` [m]."""
    y = rows["y"].astype(np.float64)
    t = rows["t"]
    out: dict[str, list[Any]] = {k: [] for k in ("t", "cycle", "segment", "level", "direction")}
    for level in levels:
        side = np.zeros(y.size, dtype=np.int8)
        side[y > level + band] = 1
        side[y < level - band] = -1  # NaN is neither: not a sample
        known = np.flatnonzero(side)
        if known.size < 2:
            continue
        turns = np.flatnonzero(np.diff(side[known])) + 1  # where the side changes, among the samples known
        for k in turns.tolist():
            i0, i1 = int(known[k - 1]), int(known[k])
            up = side[i1] > 0
            seg = y[i0 : i1 + 1] - level
            hit = np.flatnonzero(seg >= 0.0 if up else seg <= 0.0)
            j = i0 + max(1, int(hit[0])) if hit.size else i1  # first sample at or past the level
            y0, y1 = y[j - 1], y[j]
            frac = (level - y0) / (y1 - y0) if math.isfinite(y0) and y1 != y0 else 1.0
            out["t"].append(float(t[j - 1] + min(1.0, max(0.0, frac)) * (t[j] - t[j - 1])))
            out["cycle"].append(int(rows["cycle_count"][j]))
            out["segment"].append(int(rows["segment"][j]))
            out["level"].append(float(level))
            out["direction"].append("up" if up else "down")
    order = np.argsort(np.asarray(out["t"], dtype=np.float64), kind="stable")
    return {
        "t": np.asarray(out["t"], dtype=np.float64)[order],
        "cycle": np.asarray(out["cycle"], dtype=np.uint64)[order],
        "segment": np.asarray(out["segment"], dtype=np.uint16)[order],
        "level": np.asarray(out["level"], dtype=np.float64)[order],
        "direction": np.asarray(out["direction"], dtype=object)[order] if out["direction"] else np.asarray([], str),
    }


def triggers(
    rows: np.ndarray, on: str, event: str | None = None, events: Sequence[tuple[int, str, str]] = ()
) -> list[tuple[int, str]]:
    """The row index and name of each trigger: the first faulted row, each change of segment, or the row of each
    of ``events`` (loop cycle, name, condition) whose name or condition is ``event``."""
    if rows.size == 0:
        return []
    if on == "event" and event is not None:
        cycles = np.ascontiguousarray(rows["cycle"]).astype(np.int64)
        out = []
        for cycle, name, condition in events:
            if event not in (name, condition):
                continue
            i = int(np.searchsorted(cycles, cycle, side="left"))
            if i < cycles.size and cycles[i] == cycle:  # a row the run kept (not one lost to the ring)
                out.append((i, f"event {name or condition}"))
        return out
    if on == "fault":
        hit = np.flatnonzero(rows["fault"] != 0)
        return [(int(hit[0]), "fault")] if hit.size else []
    seg = rows["segment"].astype(np.int64)
    return [
        (int(i), f"segment {int(seg[i])}" if seg[i] else "end") for i in (np.flatnonzero(np.diff(seg)) + 1).tolist()
    ]


def captures(
    rows: np.ndarray,
    on: str,
    pre: float,
    post: float,
    event: str | None = None,
    events: Sequence[tuple[int, str, str]] = (),
) -> dict[str, np.ndarray]:
    """The rows within ``[-pre, +post]`` s of each trigger (at most :data:`MAX_CAPTURES`), every column."""
    t = np.ascontiguousarray(rows["t"])  # a field's view would be copied by each search
    found = triggers(rows, on, event, events)[:MAX_CAPTURES]
    at_i = np.asarray([i for i, _ in found], dtype=np.int64)
    lo = np.searchsorted(t, t[at_i] - pre - 1e-9, side="left")
    hi = np.searchsorted(t, t[at_i] + post + 1e-9, side="right")
    spans = list(zip(lo.tolist(), hi.tolist(), at_i.tolist(), strict=True))
    names = [name for _, name in found]
    take = np.concatenate([np.arange(a, b) for a, b, _ in spans]) if spans else np.zeros(0, np.int64)
    sizes = [b - a for a, b, _ in spans]
    out = {
        "capture": np.repeat(np.arange(len(spans), dtype=np.uint32), sizes),
        "trigger_cycle": np.repeat(np.asarray([rows["cycle"][i] for _, _, i in spans], dtype=np.uint64), sizes),
        "trigger": np.repeat(np.asarray(names, dtype=str), sizes),
    }
    for name in rows.dtype.names or ():
        out[name] = rows[name][take]
    return out


def asks(acq: Acquisition | None) -> bool:
    """Whether ``acq`` asks for any table."""
    return acq is not None and bool(
        acq.peak_valley or acq.level_crossings or acq.decimate is not None or acq.captures is not None
    )


def read_events(path: str) -> list[tuple[int, str, str]]:
    """The program events of a run's events table: (loop cycle, name, condition) each ("": none)."""
    import pyarrow.parquet as pq

    if not path:
        return []
    table = pq.read_table(path, columns=["loop_cycle", "source", "name", "condition"])
    cols = {k: table.column(k).to_pylist() for k in table.column_names}
    return [
        (int(c), str(n), str(k))
        for c, s, n, k in zip(cols["loop_cycle"], cols["source"], cols["name"], cols["condition"], strict=True)
        if s == "program"
    ]


def _finite(x: object) -> bool:
    """A number (not a bool) that is a finite float (an integer of 400 digits is not)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def _targets(raw: object) -> dict[int, tuple[float, float]]:
    """``{"2": [peak, valley]}`` (the recorder's) as segment -> targets, anything else left out."""
    out: dict[int, tuple[float, float]] = {}
    if not isinstance(raw, dict):
        return out
    for k, v in list(raw.items())[:MAX_TARGETS]:
        if isinstance(k, str) and k.isascii() and k.isdigit() and len(k) <= 6 and isinstance(v, list) and len(v) == 2:
            if all(_finite(x) for x in v):
                out[int(k)] = (float(v[0]), float(v[1]))
    return out


def write_tables(
    rows_path: str, acq: Acquisition, mode: str, base: str, extra: dict[str, object] | None = None
) -> dict[str, int]:
    """Read the run's rows (``<stem>.rows.parquet``), write each table as ``<base>.<name>.parquet`` (renamed into
    place whole), and return each one's rows by name. ``extra``: ``events`` (the run's events table's path) and
    ``targets`` (each segment's, :func:`hild.app.runrecord.targets_of`)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(rows_path)
    rows = np.zeros(table.num_rows, DTYPE)
    for name in DTYPE.names or ():
        if name in table.column_names:
            rows[name] = table.column(name).to_numpy(zero_copy_only=False)
    counts: dict[str, int] = {}
    extra = extra or {}
    events = read_events(str(extra.get("events") or ""))
    for name, cols in tables(rows, acq, mode, events, _targets(extra.get("targets"))).items():
        meta = {"format": "hild-acquisition 1", "table": name, "run": os.path.basename(base), "mode": mode}
        out = pa.table(cols, metadata=meta)
        path = f"{base}.{name}.parquet"
        tmp = os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.tmp")
        try:
            pq.write_table(out, tmp)
            replace_synced(tmp, Path(path))  # whole on disk before the run's JSON, written after, names it
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        counts[name] = out.num_rows
    return counts


def main(argv: list[str]) -> int:
    """``ROWS SETTINGS MODE BASE [EXTRA]``: the tables written, their rows as JSON on stdout."""
    rows_path, settings, mode, base = argv[:4]
    extra = json.loads(argv[4]) if len(argv) > 4 else {}
    try:
        os.nice(10)  # after the loop and the rest of the daemon in the CPU's queue
    except OSError:
        pass
    acq = Acquisition.model_validate_json(settings)
    print(json.dumps(write_tables(rows_path, acq, mode, base, extra if isinstance(extra, dict) else {})))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
